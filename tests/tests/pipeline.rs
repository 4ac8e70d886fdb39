//! The map pipeline across crates: a synthetic teach run written as a bundle, read back, built,
//! stored, reloaded, planned on and queried, compared with the same pipeline in memory and with the
//! scene's true geometry.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use mnav_core::geometry::distance;
use mnav_core::synthetic::{SceneSpec, synthetic_query, synthetic_teach_run};
use mnav_core::{BuildOptions, GoalSources, ImageSize, PixelMap, Pointmap};

#[test]
fn bundle_on_disk_gives_the_same_map_costs_and_costmap_as_memory() {
    let scene = synthetic_teach_run(&SceneSpec::small(16));
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bundle");
    mnav_bundle::write_teach_bundle(&dir, &scene.run, Some(&scene.goal), None).unwrap();
    let bundle = mnav_bundle::load_teach_bundle(&dir).unwrap();
    assert_eq!(bundle.goal.as_ref(), Some(&scene.goal));

    let options = BuildOptions::default();
    let from_disk = PixelMap::build(&bundle.run, &options).unwrap();
    let in_memory = PixelMap::build(&scene.run, &options).unwrap();
    assert_eq!(from_disk, in_memory);

    let map_file = tmp.path().join("teach.mnavmap");
    from_disk.save(&map_file, "bundle").unwrap();
    let (reloaded, _) = PixelMap::load(&map_file).unwrap();
    let goal_pm = &bundle.run.pointmaps[scene.goal.frame as usize];
    let costs = reloaded.plan(&scene.goal, Some(goal_pm)).unwrap();
    assert_eq!(costs, in_memory.plan(&scene.goal, Some(goal_pm)).unwrap());

    let query = synthetic_query(&scene, 7, 0.1, 0.05, ImageSize::new(64, 48), 3, 150);
    let query_dir = tmp.path().join("q");
    mnav_bundle::write_query(&query_dir, &query).unwrap();
    let loaded = mnav_bundle::load_query(&query_dir, Some(reloaded.image_size())).unwrap();
    let refs: Vec<&Pointmap> = loaded
        .references
        .iter()
        .map(|r| &bundle.run.pointmaps[r.frame as usize])
        .collect();
    let result = reloaded.query_costmap(&loaded, &refs, &costs).unwrap();
    let expected_refs: Vec<&Pointmap> = query
        .references
        .iter()
        .map(|r| &scene.run.pointmaps[r.frame as usize])
        .collect();
    assert_eq!(
        result,
        in_memory.query_costmap(&query, &expected_refs, &costs).unwrap()
    );
    // The query was taken beside frame 7, so the chosen reference is one of its neighbours.
    assert!(
        (4..=10).contains(&result.reference_frame),
        "r* = {}",
        result.reference_frame
    );
}

#[test]
fn costs_respect_the_true_geometry() {
    // Every edge weight is a true 3D distance, so a node's cost to the goal can never be shorter than
    // the straight line from its world point to the nearest goal node (up to the pixel rounding of
    // matches), and on this route it is not much longer than the route itself.
    let scene = synthetic_teach_run(&SceneSpec::small(20));
    let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
    let goal_pm = &scene.run.pointmaps[scene.goal.frame as usize];
    let costs = map.plan(&scene.goal, Some(goal_pm)).unwrap();
    let world = |frame: u32, p: &[f32; 3]| {
        let pose = scene.poses[frame as usize];
        let (fx, fz) = (pose.heading.cos(), pose.heading.sin());
        let (rx, rz) = (-pose.heading.sin(), pose.heading.cos());
        [
            pose.x + p[0] * rx + p[2] * fx,
            scene.spec.camera_height - p[1],
            pose.z + p[0] * rz + p[2] * fz,
        ]
    };
    let sources = GoalSources::resolve(&map, &scene.goal, Some(goal_pm)).unwrap();
    assert!(!sources.via_centroid);
    let goal_frame = scene.goal.frame;
    let goal_points: Vec<[f32; 3]> = map
        .frame_members(goal_frame)
        .zip(map.frame_points(goal_frame))
        .filter(|(m, _)| sources.nodes.iter().any(|s| s.0 as usize == *m))
        .map(|(_, p)| world(goal_frame, p))
        .collect();
    assert!(!goal_points.is_empty());
    let route_length = scene.spec.step * scene.spec.frames as f32;
    let mut checked = 0;
    for frame in 0..map.frame_count() as u32 {
        for (p, cost) in map
            .frame_points(frame)
            .iter()
            .zip(map.frame_member_costs(frame, &costs))
        {
            let w = world(frame, p);
            let straight = goal_points
                .iter()
                .map(|g| distance(&w, g))
                .fold(f32::INFINITY, f32::min);
            assert!(cost.is_finite(), "frame {frame}: a node cannot reach the goal");
            assert!(
                cost + 0.3 >= 0.95 * straight,
                "frame {frame}: cost {cost} below straight line {straight}"
            );
            assert!(
                cost <= 3.0 * (straight + route_length),
                "frame {frame}: cost {cost} far beyond the route"
            );
            checked += 1;
        }
    }
    assert!(checked > 500, "only {checked} nodes checked");
}
