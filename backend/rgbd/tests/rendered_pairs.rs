//! The matcher on frames the simulator renders in procedural houses, judged by the true geometry:
//! its matches must land where the true poses put them, and views with nothing in common must
//! give nothing.

// Test helpers outside #[test] functions: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use mnav_core::verify::{VerifyOptions, retain_verified};
use mnav_core::{ImageSize, Matcher, Pixel};
use mnav_rgbd::{Intrinsics, PairMatch, PreparedImage, RgbdImage, RgbdMatcher};
use mnav_sim::house::{HouseSize, procedural_house};
use mnav_sim::oracle::{View as OracleView, oracle_matches};
use mnav_sim::render::{CameraSpec, Frame, Pose2, Renderer, camera_to_world, world_to_camera};
use mnav_sim::robot::RobotSpec;
use mnav_sim::scene::Scene;

/// The simulator camera in the OpenCV convention (its pixel centres sit at `u + 0.5`).
fn intrinsics(camera: &CameraSpec) -> Intrinsics {
    let [cx, cy] = camera.principal_point();
    Intrinsics::new(camera.focal(), camera.focal(), cx - 0.5, cy - 0.5).unwrap()
}

fn rgbd(frame: &Frame, camera: &CameraSpec) -> RgbdImage {
    RgbdImage::new(
        ImageSize::new(frame.width, frame.height),
        frame.rgb.clone(),
        frame.depth.clone(),
        intrinsics(camera),
    )
    .unwrap()
}

struct View {
    frame: Frame,
    pose: Pose2,
    prepared: PreparedImage,
}

fn view(scene: &Scene, camera: &CameraSpec, pose: Pose2, matcher: &RgbdMatcher) -> View {
    let mut frame = Frame::default();
    Renderer::new().render(scene, camera, &pose, &mut frame);
    let prepared = matcher.prepare(rgbd(&frame, camera)).unwrap();
    View {
        frame,
        pose,
        prepared,
    }
}

/// Pairs of free poses `distance` apart (moving 30° off the heading and turning a little), in
/// front of something further than 0.8 m, from a scan of three houses.
fn pairs(distance: f32, turn: f32, per_house: usize) -> Vec<(Scene, Pose2, Pose2)> {
    let robot = RobotSpec::default();
    let mut out = Vec::new();
    for (seed, size) in [
        (4u64, HouseSize::Small),
        (9, HouseSize::Small),
        (21, HouseSize::Medium),
    ] {
        let scene = procedural_house(seed, size);
        let mut found = 0;
        for i in 0..2000 {
            if found == per_house {
                break;
            }
            let yaw = (i % 7) as f32 * 0.9;
            let a = Pose2 {
                x: 0.4 + (i % 23) as f32 * 0.37,
                z: 0.4 + (i / 23) as f32 * 0.41,
                yaw,
            };
            let dir = yaw + 0.5;
            let b = Pose2 {
                x: a.x + distance * dir.cos(),
                z: a.z + distance * dir.sin(),
                yaw: yaw + turn,
            };
            if !(robot.fits(&scene, a.position()) && robot.fits(&scene, b.position())) {
                continue;
            }
            let mut frame = Frame::default();
            Renderer::new().render(&scene, &CameraSpec::default(), &a, &mut frame);
            if frame.depth[120 * 320 + 160] < 0.8 {
                continue;
            }
            out.push((scene.clone(), a, b));
            found += 1;
        }
    }
    out
}

/// How many of the matches reproject (true poses, as the oracle does) within `tolerance` px.
fn agreeing(a: &View, b: &View, camera: &CameraSpec, matches: &[(Pixel, Pixel)], tolerance: f32) -> usize {
    let f = camera.focal();
    let [cx, cy] = camera.principal_point();
    matches
        .iter()
        .filter(|(pa, pb)| {
            let z = a.frame.depth[(pa.y * a.frame.width + pa.x) as usize];
            let p = [
                (pa.x as f32 + 0.5 - cx) / f * z,
                (pa.y as f32 + 0.5 - cy) / f * z,
                z,
            ];
            let world = camera_to_world(&a.pose, camera.mount_height, &p);
            let q = world_to_camera(&b.pose, camera.mount_height, &world);
            let (u, v) = (f * q[0] / q[2] + cx - 0.5, f * q[1] / q[2] + cy - 0.5);
            q[2] > 0.0 && ((u - pb.x as f32).powi(2) + (v - pb.y as f32).powi(2)).sqrt() <= tolerance
        })
        .count()
}

#[test]
fn the_pointmap_is_the_simulators_own() {
    let scene = procedural_house(4, HouseSize::Small);
    let camera = CameraSpec::default();
    let matcher = RgbdMatcher::default();
    let pose = pairs(0.3, 0.1, 1)[0].1;
    let v = view(&scene, &camera, pose, &matcher);
    let geometry = matcher.geometry(&v.prepared).unwrap();
    assert_eq!(geometry.pointmap, v.frame.pointmap(&camera));
    assert!(
        geometry
            .confidence
            .iter()
            .all(|&c| c == mnav_rgbd::VALID_DEPTH_CONFIDENCE)
    );
}

/// What the matcher did on a set of pairs.
#[derive(Debug, Default)]
struct Report {
    pairs: usize,
    matched: usize,
    matches: usize,
    within_2px: usize,
    oracle: usize,
}

/// Runs the matcher over pairs and checks each matched one: at least `min_matches` matches, ≥ 95 %
/// of them where the true poses put them (2 px), and geometric verification against the matcher's
/// own pointmaps keeps (nearly) all of them.
fn check_pairs(distance: f32, turn: f32, min_matches: usize) -> Report {
    let camera = CameraSpec::default();
    let matcher = RgbdMatcher::default();
    let mut report = Report::default();
    for (scene, pa, pb) in pairs(distance, turn, 4) {
        let (a, b) = (
            view(&scene, &camera, pa, &matcher),
            view(&scene, &camera, pb, &matcher),
        );
        let outcome = matcher.match_pair(&a.prepared, &b.prepared);
        let matches = outcome.matches();
        let ok = agreeing(&a, &b, &camera, matches, 2.0);
        let oracle = oracle_matches(
            &OracleView {
                frame: &a.frame,
                pose: a.pose,
                camera,
            },
            &OracleView {
                frame: &b.frame,
                pose: b.pose,
                camera,
            },
            4,
        );
        let see_through = outcome.second_from_first().map(|t| {
            mnav_rgbd::densify::dense_matches(
                &a.prepared.image,
                &b.prepared.image,
                &t,
                &matcher.options.dense,
            )
            .see_through_share()
        });
        eprintln!(
            "{distance} m {pa:?} -> {pb:?}: {} / {} features, {:?}, {} matches ({} oracle), {ok} within 2 px, see-through {see_through:?}",
            a.prepared.features.len(),
            b.prepared.features.len(),
            outcome.refusal(),
            matches.len(),
            oracle.len(),
        );
        report.pairs += 1;
        report.oracle += oracle.len();
        if let PairMatch::Refused(_) = outcome {
            continue;
        }
        assert!(
            matches.len() >= min_matches,
            "{pa:?} → {pb:?}: {} matches",
            matches.len()
        );
        assert!(
            ok as f32 >= 0.95 * matches.len() as f32,
            "{pa:?} → {pb:?}: {ok} of {} within 2 px",
            matches.len()
        );
        let mut kept = matches.to_vec();
        let (ga, gb) = (
            matcher.geometry(&a.prepared).unwrap(),
            matcher.geometry(&b.prepared).unwrap(),
        );
        let dropped = retain_verified(&ga.pointmap, &gb.pointmap, &mut kept, &VerifyOptions::default());
        assert!(
            dropped * 100 <= matches.len(),
            "verification dropped {dropped} of {}",
            matches.len()
        );
        report.matched += 1;
        report.matches += matches.len();
        report.within_2px += ok;
    }
    eprintln!("{distance} m: {report:?}");
    report
}

#[test]
fn near_pairs_match_densely_where_the_true_geometry_says() {
    let report = check_pairs(0.3, 0.1, 1000);
    assert_eq!(report.matched, report.pairs, "{report:?}");
    assert!(report.pairs >= 10, "{report:?}");
}

#[test]
fn pairs_a_metre_apart_match_where_the_true_geometry_says() {
    // One of the twelve looks at a nearly blank view (60 features) and is refused, not mismatched.
    let report = check_pairs(1.0, 0.25, 500);
    assert!(
        report.pairs >= 10 && report.matched + 1 >= report.pairs,
        "{report:?}"
    );
}

#[test]
fn back_to_back_views_give_nothing() {
    let camera = CameraSpec::default();
    let matcher = RgbdMatcher::default();
    for (scene, pa, _) in pairs(0.3, 0.1, 4) {
        // The same spot facing the other way: with a 120° field of view the views share nothing.
        let pb = Pose2 {
            yaw: pa.yaw + std::f32::consts::PI,
            ..pa
        };
        let (a, b) = (
            view(&scene, &camera, pa, &matcher),
            view(&scene, &camera, pb, &matcher),
        );
        let outcome = matcher.match_pair(&a.prepared, &b.prepared);
        // How close chance came: the most feature matches any rigid pose explains.
        let lift = |v: &View, k: usize| {
            let kp = v.prepared.features.keypoints()[k];
            v.prepared
                .image
                .pixel_near([kp.x, kp.y])
                .and_then(|p| v.prepared.image.point_at(p))
        };
        let lifted: Vec<mnav_rgbd::PointPair> = mnav_rgbd::matching::mutual_matches(
            a.prepared.features.descriptors(),
            b.prepared.features.descriptors(),
            &matcher.options.matching,
        )
        .iter()
        .filter_map(|m| {
            Some(mnav_rgbd::PointPair {
                first: lift(&a, m.first)?,
                second: lift(&b, m.second)?,
            })
        })
        .collect();
        let chance = mnav_rgbd::pose::estimate_pose(
            &lifted,
            &mnav_rgbd::RansacOptions {
                min_inliers: 3,
                ..matcher.options.ransac
            },
        );
        // The dense stage is a second guard: even the best chance pose (pose stage skipped)
        // explains too few pixels with depth and colour agreeing.
        let dense = chance.as_ref().map(|e| {
            mnav_rgbd::densify::dense_matches(
                &a.prepared.image,
                &b.prepared.image,
                &e.second_from_first,
                &matcher.options.dense,
            )
        });
        eprintln!(
            "back to back {pa:?}: {:?}; {} feature matches, best chance pose explains {} of them and {:?} pixels",
            outcome.refusal(),
            lifted.len(),
            chance.as_ref().map_or(0, |e| e.inliers.len()),
            dense.as_ref().map(|d| d.matches.len()),
        );
        // (A chance pose can slide one floor onto the other along its planks: then the pixels it
        // explains lie on that one plane, which the dense stage refuses as not fixing a pose.)
        if let Some(dense) = dense {
            assert!(
                dense.matches.len() < matcher.options.dense.min_matches
                    || dense.thickness < matcher.options.dense.min_thickness,
                "{pa:?}: {} matches, {} m thick",
                dense.matches.len(),
                dense.thickness
            );
        }
        let pair = matcher.correspondences(&a.prepared, &b.prepared).unwrap();
        assert!(pair.matches.is_empty());
    }
}

/// The true relative pose of two views (first camera frame → second).
fn true_pose(a: &View, b: &View) -> nalgebra::Isometry3<f32> {
    mnav_sim::render::relative_camera_pose(&b.pose, &a.pose)
}

/// Views of one room from opposite ends, facing each other: features cannot match them, but from a
/// tracked guess of their pose ICP and the warp find the floor and walls both see. From a guess a
/// few centimetres and degrees off the refined pose is no further off than the guess (directions
/// the depth does not fix stay where the guess put them); the same guess for views that share
/// nothing is refused.
#[test]
fn a_tracked_pose_matches_views_that_face_each_other() {
    let camera = CameraSpec::default();
    let matcher = RgbdMatcher::default();
    let robot = RobotSpec::default();
    let nudge = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(0.04, -0.01, 0.03),
        nalgebra::Vector3::new(0.0, 0.05, 0.01),
    );
    // How far (pixels, on average over the first view's points the true pose shows in the
    // second) a pose puts them from where they are.
    let error = |a: &View, t: &nalgebra::Isometry3<f32>, truth: &nalgebra::Isometry3<f32>| {
        let k = a.prepared.image.intrinsics();
        let (mut sum, mut n) = (0.0, 0);
        for v in (2..a.frame.height).step_by(4) {
            for u in (2..a.frame.width).step_by(4) {
                let Some(p) = a.prepared.image.point_at(Pixel::new(u, v)) else {
                    continue;
                };
                let (Some(want), Some(got)) = (k.project(&(truth * p)), k.project(&(t * p))) else {
                    continue;
                };
                if (0.0..a.frame.width as f32).contains(&want[0])
                    && (0.0..a.frame.height as f32).contains(&want[1])
                {
                    sum += ((want[0] - got[0]).powi(2) + (want[1] - got[1]).powi(2)).sqrt();
                    n += 1;
                }
            }
        }
        sum / n.max(1) as f32
    };
    let (mut tried, mut matched) = (0, 0);
    for (scene, pa, _) in pairs(0.3, 0.1, 4) {
        // 1.5 m ahead, turned round.
        let pb = Pose2 {
            x: pa.x + 1.5 * pa.yaw.cos(),
            z: pa.z + 1.5 * pa.yaw.sin(),
            yaw: pa.yaw + std::f32::consts::PI,
        };
        if !robot.fits(&scene, pb.position()) {
            continue;
        }
        let (a, b) = (
            view(&scene, &camera, pa, &matcher),
            view(&scene, &camera, pb, &matcher),
        );
        let truth = true_pose(&a, &b);
        let by_features = matcher.match_pair(&a.prepared, &b.prepared);
        let exact = matcher.match_from_pose(&a.prepared, &b.prepared, &truth);
        let guess = nudge * truth;
        let tracked = matcher.match_from_pose(&a.prepared, &b.prepared, &guess);
        eprintln!(
            "facing {pa:?} -> {pb:?}: features {:?} ({} matches); from the truth {:?} ({:?} px), {} matches; \
             from the guess {:?}, {} matches, {:?} px off (the guess {:?})",
            by_features.refusal(),
            by_features.matches().len(),
            exact.refusal(),
            exact.second_from_first().map(|t| error(&a, &t, &truth)),
            exact.matches().len(),
            tracked.refusal(),
            tracked.matches().len(),
            tracked.second_from_first().map(|t| error(&a, &t, &truth)),
            error(&a, &guess, &truth),
        );
        tried += 1;
        // ICP from a guess ends no further off than the guess, or than 2 px on average (depth
        // alone fixes a pose to about a pixel here: starting at the truth it settles 0–1.7 px
        // off), give or take half a pixel (a floor alone fixes its height and tilt, and the
        // guess's error in the plane then shows a little differently).
        for (start, outcome) in [(truth, &exact), (guess, &tracked)] {
            if let Some(refined) = outcome.second_from_first() {
                let (refined, guessed) = (error(&a, &refined, &truth), error(&a, &start, &truth));
                assert!(
                    refined <= guessed.max(2.0) + 0.5,
                    "{pa:?}: the refined pose is {refined} px off, its start {guessed} px"
                );
                assert!(
                    outcome.matches().len() >= 200,
                    "{pa:?}: {} matches",
                    outcome.matches().len()
                );
            }
        }
        matched += usize::from(tracked.refusal().is_none());
        // Back to back at the first pose, the same guess finds nothing.
        let away = view(
            &scene,
            &camera,
            Pose2 {
                yaw: pa.yaw + std::f32::consts::PI,
                ..pa
            },
            &matcher,
        );
        let truth = true_pose(&a, &away);
        let nothing = matcher.match_from_pose(&a.prepared, &away.prepared, &(nudge * truth));
        assert!(nothing.matches().is_empty(), "{pa:?}: {:?}", nothing.refusal());
    }
    assert!(
        tried >= 6 && matched * 4 >= tried * 3,
        "{matched} of {tried} matched"
    );
}
