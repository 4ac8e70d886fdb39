//! Teach routes: a seeded tour through several rooms along geodesic shortest paths.

use mnav_core::rng::SplitMix64;

use crate::geodesic::GeodesicMap;
use crate::render::Pose2;
use crate::robot::RobotSpec;
use crate::scene::Scene;

/// Extra clearance of planned routes beyond the robot's radius: geodesic paths touch the inflated
/// obstacles, and a follower needs room for its tracking error.
pub const ROUTE_CLEARANCE: f32 = 0.1;

/// The geodesic map routes are planned on: obstacles inflated by the radius plus [`ROUTE_CLEARANCE`].
pub fn route_planner(scene: &Scene, robot: &RobotSpec) -> GeodesicMap {
    inflated_map(scene, robot, robot.radius + ROUTE_CLEARANCE)
}

/// The exact geodesic map of where the robot fits: obstacles it cannot pass under, inflated by its
/// radius (what episode distances, success and labels are measured on).
pub fn robot_geodesics(scene: &Scene, robot: &RobotSpec) -> GeodesicMap {
    inflated_map(scene, robot, robot.radius)
}

fn inflated_map(scene: &Scene, robot: &RobotSpec, radius: f32) -> GeodesicMap {
    GeodesicMap::new(scene.bounds, &scene.obstacle_footprints(robot.height), radius)
}

/// A free point near `target` for the robot (searching outwards on rings), if any within 2 m.
pub fn free_point_near(scene: &Scene, robot: &RobotSpec, target: [f32; 2]) -> Option<[f32; 2]> {
    let margin = RobotSpec {
        radius: robot.radius + ROUTE_CLEARANCE + 0.05,
        ..*robot
    };
    if margin.fits(scene, target) {
        return Some(target);
    }
    for ring in 1..=20 {
        let r = ring as f32 * 0.1;
        let steps = 8 * ring;
        for k in 0..steps {
            let a = k as f32 / steps as f32 * std::f32::consts::TAU;
            let p = [target[0] + r * a.cos(), target[1] + r * a.sin()];
            if margin.fits(scene, p) {
                return Some(p);
            }
        }
    }
    None
}

/// Where a robot starts when nothing says otherwise: a free point near the middle of the first room
/// (of the whole scene when it has no rooms, as an imported mesh may not), facing +x.
pub fn default_start(scene: &Scene, robot: &RobotSpec) -> Option<Pose2> {
    let target = scene
        .rooms
        .first()
        .map(|r| r.rect.centre())
        .unwrap_or_else(|| scene.bounds.centre());
    free_point_near(scene, robot, target).map(|[x, z]| Pose2 { x, z, yaw: 0.0 })
}

/// A teach route on a [`route_planner`] map: starting in a random room, it visits `rooms` other rooms (fewer if the house has
/// fewer reachable ones) in a seeded order. Returns the start pose (facing along the route) and the
/// whole path as a polyline.
pub fn teach_route(
    scene: &Scene,
    geodesics: &GeodesicMap,
    robot: &RobotSpec,
    seed: u64,
    rooms: usize,
) -> Option<(Pose2, Vec<[f32; 2]>)> {
    let mut rng = SplitMix64::new(seed ^ 0x0052_4f55_5445);
    // Room centres; a scene of one room (an imported mesh) gets a jittered 3 × 3 grid instead.
    let mut targets: Vec<[f32; 2]> = scene.rooms.iter().map(|r| r.rect.centre()).collect();
    if targets.len() < 2 {
        targets.clear();
        let b = scene.bounds;
        for i in 0..3 {
            for j in 0..3 {
                let u = (i as f32 + 0.25 + 0.5 * rng.unit()) / 3.0;
                let v = (j as f32 + 0.25 + 0.5 * rng.unit()) / 3.0;
                targets.push([b.min[0] + u * b.width(), b.min[1] + v * b.depth()]);
            }
        }
    }
    for i in (1..targets.len()).rev() {
        targets.swap(i, rng.below(i + 1));
    }
    let mut points = targets
        .into_iter()
        .filter_map(|t| free_point_near(scene, robot, t));
    let start = points.next()?;
    let mut path = vec![start];
    let mut here = start;
    let mut visited = 0;
    for target in points {
        if visited == rooms {
            break;
        }
        if let Some(leg) = geodesics.path(here, target) {
            path.extend(leg.into_iter().skip(1));
            here = target;
            visited += 1;
        }
    }
    if visited == 0 {
        return None;
    }
    let next = path.get(1).copied().unwrap_or(start);
    let yaw = (next[1] - start[1]).atan2(next[0] - start[0]);
    Some((
        Pose2 {
            x: start[0],
            z: start[1],
            yaw,
        },
        path,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::{HouseSize, procedural_house};
    use crate::teach::drive_path;

    #[test]
    fn default_starts_are_free() {
        let robot = RobotSpec::default();
        for seed in 0..4 {
            let scene = procedural_house(seed, HouseSize::Small);
            let start = default_start(&scene, &robot).unwrap();
            assert!(robot.fits(&scene, start.position()), "seed {seed}: {start:?}");
            let [cx, cz] = scene.rooms[0].rect.centre();
            assert!(
                (start.x - cx).hypot(start.z - cz) <= 2.0 + 1e-4,
                "seed {seed}: near the first room"
            );
        }
    }

    #[test]
    fn routes_are_driven_to_their_end() {
        let robot = RobotSpec::default();
        for seed in 0..8 {
            for size in [HouseSize::Small, HouseSize::Medium] {
                let scene = procedural_house(seed, size);
                let planner = route_planner(&scene, &robot);
                let (start, path) = teach_route(&scene, &planner, &robot, seed, 3).unwrap();
                let end = *path.last().unwrap();
                let trajectory = drive_path(&scene, &robot, start, &path, 40_000);
                let last = trajectory.last().unwrap().position();
                let gap = ((last[0] - end[0]).powi(2) + (last[1] - end[1]).powi(2)).sqrt();
                assert!(
                    gap < 0.1,
                    "{size:?} seed {seed}: stopped {gap:.2} m short after {} steps",
                    trajectory.len()
                );
            }
        }
    }
}
