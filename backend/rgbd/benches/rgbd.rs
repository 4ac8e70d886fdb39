//! Feature extraction of one 320×240 rendered frame, one pair matching (frames 0.3 m and 1 m
//! apart), and the navigation loop's work per camera frame (one extraction + 8 pair matchings;
//! target < 80 ms on one core). `RAYON_NUM_THREADS=1 cargo bench -p mnav-rgbd` for one core (the
//! ORB extractor parallelises its pyramid levels with rayon).

#![allow(clippy::unwrap_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use mnav_core::ImageSize;
use mnav_rgbd::{Intrinsics, PreparedImage, RgbdImage, RgbdMatcher, features};
use mnav_sim::house::{HouseSize, procedural_house};
use mnav_sim::render::{CameraSpec, Frame, Pose2, Renderer};
use mnav_sim::robot::RobotSpec;

fn image(scene: &mnav_sim::scene::Scene, pose: &Pose2) -> RgbdImage {
    let camera = CameraSpec::default();
    let mut frame = Frame::default();
    Renderer::new().render(scene, &camera, pose, &mut frame);
    let [cx, cy] = camera.principal_point();
    let k = Intrinsics::new(camera.focal(), camera.focal(), cx - 0.5, cy - 0.5).unwrap();
    RgbdImage::new(
        ImageSize::new(frame.width, frame.height),
        frame.rgb,
        frame.depth,
        k,
    )
    .unwrap()
}

/// A free pose of house 4 looking into a room, and views from 0.3 m and 1 m further on.
fn views(matcher: &RgbdMatcher) -> (PreparedImage, PreparedImage, PreparedImage) {
    let scene = procedural_house(4, HouseSize::Small);
    let robot = RobotSpec::default();
    let at = |p: &Pose2, d: f32, turn: f32| Pose2 {
        x: p.x + d * (p.yaw + 0.5).cos(),
        z: p.z + d * (p.yaw + 0.5).sin(),
        yaw: p.yaw + turn,
    };
    // A spot the integration tests also use (both pairs match there).
    let start = Pose2 {
        x: 0.77,
        z: 0.4,
        yaw: 0.9,
    };
    assert!(robot.fits(&scene, start.position()) && robot.fits(&scene, at(&start, 1.0, 0.25).position()));
    let prepare = |p: &Pose2| matcher.prepare(image(&scene, p)).unwrap();
    (
        prepare(&start),
        prepare(&at(&start, 0.3, 0.1)),
        prepare(&at(&start, 1.0, 0.25)),
    )
}

fn rgbd(c: &mut Criterion) {
    let matcher = RgbdMatcher::default();
    let (a, near, far) = views(&matcher);
    assert!(!matcher.match_pair(&a, &near).matches().is_empty());
    assert!(!matcher.match_pair(&a, &far).matches().is_empty());
    let mut group = c.benchmark_group("rgbd_320x240");
    group.sample_size(20);
    group.bench_function("extract", |b| {
        b.iter(|| features::extract(&a.image, &matcher.options.features).unwrap())
    });
    group.bench_function("match_pair_0.3m", |b| b.iter(|| matcher.match_pair(&a, &near)));
    group.bench_function("match_pair_1m", |b| b.iter(|| matcher.match_pair(&a, &far)));
    // What a lost view costs per map frame: the whole map is searched by this.
    group.bench_function("feature_pose_1m", |b| b.iter(|| matcher.feature_pose(&a, &far)));
    // The localiser's step: extract the camera frame, match it to 8 map frames (here the two
    // views, four times each).
    group.bench_function("frame_against_8_map_frames", |b| {
        b.iter(|| {
            let live = matcher.prepare(a.image.clone()).unwrap();
            (0..8)
                .map(|k| {
                    matcher
                        .match_pair(&live, if k % 2 == 0 { &near } else { &far })
                        .matches()
                        .len()
                })
                .sum::<usize>()
        })
    });
    group.finish();
}

criterion_group!(benches, rgbd);
criterion_main!(benches);
