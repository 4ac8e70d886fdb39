//! Teach runs in the simulator: drive a route, keep keyframes, and turn them into a teach run
//! (pointmaps, windowed and loop-closure matches from the oracle matcher) plus a goal object in the last frame.

use mnav_core::{Goal, PairMatches, Pixel, TeachRun};

use crate::oracle::{NoiseModel, View, oracle_matches};
use crate::render::{CameraSpec, Frame, Pose2, Renderer};
use crate::robot::{RobotSpec, wrap_angle};
use crate::scene::{CEILING_INSTANCE, Category, FLOOR_INSTANCE, Scene};

/// How a teach run is recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeachConfig {
    pub camera: CameraSpec,
    pub robot: RobotSpec,
    /// A keyframe is kept after this much driving (metres) ...
    pub keyframe_distance: f32,
    /// ... or this much turning (radians).
    pub keyframe_angle: f32,
    /// Each keyframe is matched with this many following keyframes (|W|).
    pub window: usize,
    /// The oracle samples one pixel in `match_stride × match_stride`.
    pub match_stride: u32,
    pub noise: NoiseModel,
    /// Give up driving after this many steps.
    pub max_steps: usize,
    /// Keyframes that pass a place again are matched too.
    pub loop_closure: LoopClosure,
    /// Matches that disagree with the transform between their two views are dropped before they
    /// enter a map or a costmap ([`mnav_core::verify`], default thresholds); `false` keeps every
    /// match the matcher reports, as the published pipeline does.
    pub verify: bool,
}

/// Loop closure: keyframes far apart along the route but near each other in space are matched
/// too, so a route that passes a place twice is one place in the map and costs to the goal do not
/// go the long way round. Candidates come from keyframe positions (the simulator's oracle
/// retriever, as its localisation is; a real robot's recorded odometry plays that part) and are
/// kept only when the matcher finds enough matches, as any other pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopClosure {
    /// Keyframes at most this far apart (metres) are candidates; 0 turns loop closure off.
    pub max_distance: f32,
    /// ... when the route between them is at least this much longer (metres) than the straight
    /// line, so neighbours in the sequence (already matched through the window) are left alone.
    pub min_detour: f32,
    /// A candidate pair is kept with at least this many matches.
    pub min_matches: usize,
    /// Each keyframe is matched with at most this many later loop partners, nearest first.
    pub per_frame: usize,
}

impl LoopClosure {
    pub const OFF: LoopClosure = LoopClosure {
        max_distance: 0.0,
        min_detour: 0.0,
        min_matches: 0,
        per_frame: 0,
    };

    /// The candidate pairs `(a, b)`, `a < b`, for keyframes at `poses` (see the type's notes).
    pub fn candidates(&self, poses: &[Pose2], window: usize) -> Vec<(usize, usize)> {
        if self.max_distance <= 0.0 || self.per_frame == 0 {
            return Vec::new();
        }
        // Route length from the first keyframe to each keyframe.
        let mut along = Vec::with_capacity(poses.len());
        let mut total = 0.0f32;
        for (i, pose) in poses.iter().enumerate() {
            if i > 0 {
                total += dist(poses[i - 1].position(), pose.position());
            }
            along.push(total);
        }
        let mut out = Vec::new();
        for a in 0..poses.len() {
            let mut partners: Vec<(f32, usize)> = (a + 1 + window..poses.len())
                .filter_map(|b| {
                    let d = dist(poses[a].position(), poses[b].position());
                    (d <= self.max_distance && along[b] - along[a] - d >= self.min_detour).then_some((d, b))
                })
                .collect();
            partners.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            out.extend(partners.into_iter().take(self.per_frame).map(|(_, b)| (a, b)));
        }
        out
    }
}

impl Default for LoopClosure {
    fn default() -> Self {
        Self {
            max_distance: 1.5,
            min_detour: 3.0,
            min_matches: 40,
            per_frame: 2,
        }
    }
}

impl Default for TeachConfig {
    fn default() -> Self {
        Self {
            camera: CameraSpec::default(),
            robot: RobotSpec::default(),
            keyframe_distance: 0.3,
            keyframe_angle: 15f32.to_radians(),
            window: 3,
            match_stride: 8,
            noise: NoiseModel {
                preset: crate::oracle::NoisePreset::None,
                seed: 0,
            },
            max_steps: 40_000,
            loop_closure: LoopClosure::default(),
            verify: true,
        }
    }
}

/// Drives along a polyline with a pure-pursuit follower; returns every step's pose.
///
/// The robot's progress is its projection on the path, searched only a little ahead so that a path
/// doubling back is followed to its turn; it steers at the point `LOOKAHEAD` metres further along
/// the path (not the nearest vertex by straight distance, which may lie behind a door post).
pub fn drive_path(
    scene: &Scene,
    robot: &RobotSpec,
    start: Pose2,
    path: &[[f32; 2]],
    max_steps: usize,
) -> Vec<Pose2> {
    const LOOKAHEAD: f32 = 0.3;
    let mut pose = start;
    let mut poses = vec![pose];
    let Some(&goal) = path.last() else {
        return poses;
    };
    let polyline = Polyline::new(path);
    let mut progress = 0.0f32;
    for _ in 0..max_steps {
        let p = pose.position();
        progress = polyline.project(p, progress, progress + 4.0 * robot.max_linear_step + 0.5);
        if polyline.length - progress < 0.05 && dist(p, goal) < 0.08 {
            break;
        }
        let target = polyline.point_at(progress + LOOKAHEAD);
        let wanted = (target[1] - p[1]).atan2(target[0] - p[0]);
        let error = wrap_angle(wanted - pose.yaw);
        // ROS convention: positive angular turns left, which lowers this crate's yaw.
        let angular = -error;
        let linear = if error.abs() < 0.35 {
            robot.max_linear_step.min(dist(p, goal))
        } else {
            0.0
        };
        robot.step(scene, &mut pose, linear, angular);
        poses.push(pose);
    }
    poses
}

/// How far along the path the follower aims (metres).
pub const LOOKAHEAD: f32 = 0.3;

/// The command that heads for `target`: turn towards it, driving only when roughly facing it, and
/// never further than `remaining`. ROS convention: positive angular turns left, which lowers this
/// crate's yaw.
fn steer(robot: &RobotSpec, pose: &Pose2, target: [f32; 2], remaining: f32) -> (f32, f32) {
    let p = pose.position();
    let wanted = (target[1] - p[1]).atan2(target[0] - p[0]);
    let error = wrap_angle(wanted - pose.yaw);
    let linear = if error.abs() < 0.35 {
        robot.max_linear_step.min(remaining)
    } else {
        0.0
    };
    (linear, -error)
}

/// The pure-pursuit command for a path that starts at the robot (as a geodesic query returns it),
/// aiming `lookahead` metres along it (shorter cuts corners less).
pub fn pursue(robot: &RobotSpec, pose: &Pose2, path: &[[f32; 2]], lookahead: f32) -> (f32, f32) {
    let polyline = Polyline::new(path);
    steer(robot, pose, polyline.point_at(lookahead), polyline.length)
}

/// A polyline with cumulative lengths.
struct Polyline<'a> {
    points: &'a [[f32; 2]],
    cumulative: Vec<f32>,
    length: f32,
}

impl<'a> Polyline<'a> {
    fn new(points: &'a [[f32; 2]]) -> Self {
        let mut cumulative = vec![0.0];
        for w in points.windows(2) {
            let last = cumulative.last().copied().unwrap_or(0.0);
            cumulative.push(last + dist(w[0], w[1]));
        }
        let length = cumulative.last().copied().unwrap_or(0.0);
        Self {
            points,
            cumulative,
            length,
        }
    }

    /// Arc length of the point of the path nearest `p` among arc lengths in `[from, to]`.
    fn project(&self, p: [f32; 2], from: f32, to: f32) -> f32 {
        let mut best = (f32::INFINITY, from);
        for i in 0..self.points.len().saturating_sub(1) {
            let (s0, s1) = (self.cumulative[i], self.cumulative[i + 1]);
            if s1 < from || s0 > to {
                continue;
            }
            let (a, b) = (self.points[i], self.points[i + 1]);
            let (dx, dz) = (b[0] - a[0], b[1] - a[1]);
            let len2 = dx * dx + dz * dz;
            let t = if len2 > 0.0 {
                (((p[0] - a[0]) * dx + (p[1] - a[1]) * dz) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let s = (s0 + t * (s1 - s0)).clamp(from, to);
            let q = self.point_at(s);
            let d = dist(p, q);
            if d < best.0 {
                best = (d, s);
            }
        }
        best.1.max(from)
    }

    fn point_at(&self, s: f32) -> [f32; 2] {
        let s = s.clamp(0.0, self.length);
        let i = self
            .cumulative
            .partition_point(|&c| c <= s)
            .saturating_sub(1)
            .min(self.points.len().saturating_sub(2));
        if self.points.len() < 2 {
            return self.points.first().copied().unwrap_or([0.0; 2]);
        }
        let (s0, s1) = (self.cumulative[i], self.cumulative[i + 1]);
        let t = if s1 > s0 { (s - s0) / (s1 - s0) } else { 0.0 };
        let (a, b) = (self.points[i], self.points[i + 1]);
        [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
    }
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The keyframes of a trajectory: the first pose, then one whenever the robot has driven
/// `keyframe_distance` or turned `keyframe_angle` since the last, and the final pose.
pub fn keyframes(trajectory: &[Pose2], config: &TeachConfig) -> Vec<Pose2> {
    let mut out: Vec<Pose2> = Vec::new();
    for pose in trajectory {
        let keep = match out.last() {
            None => true,
            Some(last) => {
                dist(last.position(), pose.position()) >= config.keyframe_distance
                    || wrap_angle(last.yaw - pose.yaw).abs() >= config.keyframe_angle
            }
        };
        if keep {
            out.push(*pose);
        }
    }
    if let (Some(last), Some(end)) = (out.last(), trajectory.last())
        && last != end
    {
        out.push(*end);
    }
    out
}

/// A recorded teach run: keyframe poses and renders, and the teach run the map is built from.
#[derive(Debug, Clone, Default)]
pub struct TeachRecording {
    pub poses: Vec<Pose2>,
    pub frames: Vec<Frame>,
    pub run: TeachRun,
    pub goal: Option<Goal>,
    /// Instance id of the goal object.
    pub goal_instance: Option<u32>,
}

/// Renders the keyframes and computes pointmaps (with confidence) and windowed oracle matches.
pub fn record_teach(scene: &Scene, keyframe_poses: &[Pose2], config: &TeachConfig) -> TeachRecording {
    // A callback that never cancels always gives a recording.
    record_teach_with_progress(scene, keyframe_poses, config, &mut |_, _| true).unwrap_or_default()
}

/// [`record_teach`] for long runs: `progress(done, total)` is called after every rendered frame and
/// every matched pair (`total` = frames + pairs) and cancels the recording by returning `false`
/// (then `None`).
pub fn record_teach_with_progress(
    scene: &Scene,
    keyframe_poses: &[Pose2],
    config: &TeachConfig,
    progress: &mut dyn FnMut(usize, usize) -> bool,
) -> Option<TeachRecording> {
    let frames = render_keyframes(scene, keyframe_poses, config, progress)?;
    teach_from_frames(scene, keyframe_poses, frames, config, progress)
}

/// Number of frame pairs matched for `frames` keyframes: the window's and `loops` loop candidates.
fn pair_count(frames: usize, window: usize, loops: usize) -> usize {
    (0..frames).map(|a| window.min(frames - a - 1)).sum::<usize>() + loops
}

/// Renders every keyframe (the first half of a teach recording's work).
pub fn render_keyframes(
    scene: &Scene,
    keyframe_poses: &[Pose2],
    config: &TeachConfig,
    progress: &mut dyn FnMut(usize, usize) -> bool,
) -> Option<Vec<Frame>> {
    let loops = config
        .loop_closure
        .candidates(keyframe_poses, config.window)
        .len();
    let total = keyframe_poses.len() + pair_count(keyframe_poses.len(), config.window, loops);
    let mut renderer = Renderer::new();
    let mut frames = Vec::with_capacity(keyframe_poses.len());
    for (i, pose) in keyframe_poses.iter().enumerate() {
        let mut frame = Frame::default();
        renderer.render(scene, &config.camera, pose, &mut frame);
        frames.push(frame);
        if !progress(i + 1, total) {
            return None;
        }
    }
    Some(frames)
}

fn teach_from_frames(
    scene: &Scene,
    keyframe_poses: &[Pose2],
    frames: Vec<Frame>,
    config: &TeachConfig,
    progress: &mut dyn FnMut(usize, usize) -> bool,
) -> Option<TeachRecording> {
    let loops = config.loop_closure.candidates(keyframe_poses, config.window);
    let total = frames.len() + pair_count(frames.len(), config.window, loops.len());
    let mut done = frames.len();
    let mut pointmaps = Vec::with_capacity(frames.len());
    let mut confidences = Vec::with_capacity(frames.len());
    for (i, frame) in frames.iter().enumerate() {
        let (pm, conf) = config.noise.pointmap(frame, &config.camera, i as u64);
        pointmaps.push(pm);
        confidences.push(conf);
    }
    let mut pairs = Vec::new();
    let view = |i: usize| View {
        frame: &frames[i],
        pose: keyframe_poses[i],
        camera: config.camera,
    };
    for a in 0..frames.len() {
        for b in a + 1..(a + 1 + config.window).min(frames.len()) {
            let exact = oracle_matches(&view(a), &view(b), config.match_stride);
            let index = (a * config.window + (b - a)) as u64;
            let matches = config
                .noise
                .matches(exact, config.camera.width, config.camera.height, index);
            pairs.push(PairMatches {
                frame_a: a as u32,
                frame_b: b as u32,
                matches,
            });
            done += 1;
            if !progress(done, total) {
                return None;
            }
        }
    }
    for (a, b) in loops {
        let exact = oracle_matches(&view(a), &view(b), config.match_stride);
        // A noise stream of its own, apart from the window's pair indices.
        let index = (1u64 << 62) | ((a as u64) << 31) | b as u64;
        let matches = config
            .noise
            .matches(exact, config.camera.width, config.camera.height, index);
        if matches.len() >= config.loop_closure.min_matches {
            pairs.push(PairMatches {
                frame_a: a as u32,
                frame_b: b as u32,
                matches,
            });
        }
        done += 1;
        if !progress(done, total) {
            return None;
        }
    }
    let (goal, goal_instance) = match frames.last() {
        Some(last) => goal_in_frame(scene, last, frames.len() as u32 - 1),
        None => (None, None),
    };
    Some(TeachRecording {
        poses: keyframe_poses.to_vec(),
        frames,
        run: TeachRun {
            pointmaps,
            confidences,
            pairs,
        },
        goal,
        goal_instance,
    })
}

/// Whether instance `id` is an object (furniture, not wall, floor or ceiling).
pub fn is_object(scene: &Scene, id: u32) -> bool {
    if id == 0 || id == FLOOR_INSTANCE || id == CEILING_INSTANCE {
        return false;
    }
    scene
        .boxes
        .iter()
        .any(|b| b.instance == id && b.category != Category::Wall)
        || scene.mesh.as_ref().is_some_and(|m| {
            m.instances().iter().any(|i| {
                i.id == id
                    && i.stands_on_floor()
                    && !matches!(i.category, Category::Wall | Category::Floor | Category::Ceiling)
            })
        })
}

/// The goal object of a frame: the object (not wall, floor or ceiling) covering the most pixels.
pub fn goal_in_frame(scene: &Scene, frame: &Frame, frame_index: u32) -> (Option<Goal>, Option<u32>) {
    let mut counts: std::collections::BTreeMap<u32, usize> = std::collections::BTreeMap::new();
    for &id in &frame.instance {
        if id != 0 && id != FLOOR_INSTANCE && id != CEILING_INSTANCE {
            *counts.entry(id).or_default() += 1;
        }
    }
    let best = counts
        .iter()
        .filter(|(id, n)| is_object(scene, **id) && **n >= 30)
        .max_by_key(|(id, n)| (**n, u32::MAX - **id));
    let Some((&instance, _)) = best else {
        return (None, None);
    };
    let pixels = frame
        .instance
        .iter()
        .enumerate()
        .filter(|(_, id)| **id == instance)
        .map(|(i, _)| Pixel::new(i as u32 % frame.width, i as u32 / frame.width))
        .collect();
    (
        Some(Goal {
            frame: frame_index,
            pixels,
        }),
        Some(instance),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::{HouseSize, procedural_house};

    /// A small procedural house and a teach configuration with a 96 × 72 camera.
    fn small_house_at_96x72() -> (Scene, TeachConfig) {
        let config = TeachConfig {
            camera: CameraSpec {
                width: 96,
                height: 72,
                ..CameraSpec::default()
            },
            ..TeachConfig::default()
        };
        (procedural_house(9, HouseSize::Small), config)
    }

    fn pose_at(x: f32, z: f32) -> Pose2 {
        Pose2 { x, z, yaw: 0.0 }
    }

    #[test]
    fn loop_candidates_are_revisits_beyond_the_window() {
        // Out along z = 0, round a 1 m x 2 m loop, and along z = 0 again.
        let mut poses = Vec::new();
        let mut leg = |from: [f32; 2], to: [f32; 2]| {
            for k in 0..10 {
                let t = k as f32 / 10.0;
                poses.push(pose_at(
                    from[0] + (to[0] - from[0]) * t,
                    from[1] + (to[1] - from[1]) * t,
                ));
            }
        };
        leg([0.0, 0.0], [2.0, 0.0]);
        leg([2.0, 0.0], [2.0, 1.0]);
        leg([2.0, 1.0], [0.0, 1.0]);
        leg([0.0, 1.0], [0.0, 0.0]);
        leg([0.0, 0.0], [2.0, 0.0]);
        let closure = LoopClosure::default();
        let pairs = closure.candidates(&poses, 3);
        assert!(!pairs.is_empty());
        for &(a, b) in &pairs {
            assert!(a + 3 < b, "{a}, {b} is in the window");
            let d = dist(poses[a].position(), poses[b].position());
            assert!(d <= closure.max_distance);
            let route: f32 = (a..b)
                .map(|i| dist(poses[i].position(), poses[i + 1].position()))
                .sum();
            assert!(
                route - d >= closure.min_detour,
                "{a}, {b}: a detour of {}",
                route - d
            );
        }
        for a in 0..poses.len() {
            assert!(pairs.iter().filter(|p| p.0 == a).count() <= closure.per_frame);
        }
        // The first leg's keyframes meet the last leg's (the same places, 6 m of route apart).
        assert!(
            pairs
                .iter()
                .any(|&(a, b)| a < 10 && b >= 40 && dist(poses[a].position(), poses[b].position()) < 0.01)
        );
        assert!(LoopClosure::OFF.candidates(&poses, 3).is_empty());
    }

    #[test]
    fn loop_closure_joins_a_route_that_comes_back() {
        let (scene, base) = small_house_at_96x72();
        let room = scene.rooms[0].rect;
        let c = room.centre();
        // Round a loop in the room and along its first side again, in the same direction.
        let path = [
            c,
            [c[0] + 1.0, c[1]],
            [c[0] + 1.0, c[1] + 0.8],
            [c[0] - 0.4, c[1] + 0.8],
            [c[0] - 0.4, c[1]],
            [c[0] + 0.6, c[1]],
        ];
        // Keyframes every 0.25 m along each side, turning on the spot at corners (30 degree steps).
        let mut keys: Vec<Pose2> = Vec::new();
        for w in path.windows(2) {
            let yaw = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
            if let Some(last) = keys.last().copied() {
                let turn = wrap_angle(yaw - last.yaw);
                let steps = (turn.abs() / 30f32.to_radians()).ceil() as usize;
                for k in 1..steps {
                    keys.push(Pose2 {
                        yaw: last.yaw + turn * k as f32 / steps as f32,
                        ..last
                    });
                }
            }
            let n = (dist(w[0], w[1]) / 0.25).ceil() as usize;
            for k in 0..n {
                let t = k as f32 / n as f32;
                let p = [
                    w[0][0] + (w[1][0] - w[0][0]) * t,
                    w[0][1] + (w[1][1] - w[0][1]) * t,
                ];
                assert!(base.robot.fits(&scene, p));
                keys.push(Pose2 {
                    x: p[0],
                    z: p[1],
                    yaw,
                });
            }
        }
        let least_costs = |config: &TeachConfig| {
            let recording = record_teach(&scene, &keys, config);
            let map =
                mnav_core::PixelMap::build(&recording.run, &mnav_core::BuildOptions::default()).unwrap();
            // The goal: the floor where the route began, as the first keyframe sees it.
            let goal = mnav_core::Goal {
                frame: 0,
                pixels: (0..96).map(|x| Pixel::new(x, 71)).collect(),
            };
            let costs = map.plan(&goal, recording.run.pointmaps.first()).unwrap();
            let last = keys.len() as u32 - 1;
            let least = map
                .frame_member_costs(last, &costs)
                .into_iter()
                .fold(f32::INFINITY, f32::min);
            (recording.run.pairs.len(), least)
        };
        let windowed = TeachConfig {
            loop_closure: LoopClosure::OFF,
            ..base
        };
        let (pairs_without, cost_without) = least_costs(&windowed);
        let (pairs_with, cost_with) = least_costs(&base);
        assert!(
            pairs_with > pairs_without,
            "{pairs_with} pairs with loop closure, {pairs_without} without"
        );
        // Without loop closure the last keyframe reaches the start only the long way round the loop.
        assert!(cost_without > 2.5, "{cost_without} m without loop closure");
        assert!(cost_with < 1.5, "{cost_with} m with loop closure");
    }

    #[test]
    fn a_driven_path_gives_a_connected_teach_run() {
        let (scene, config) = small_house_at_96x72();
        let room = scene.rooms[0].rect;
        let start = Pose2 {
            x: room.centre()[0],
            z: room.centre()[1],
            yaw: 0.0,
        };
        assert!(config.robot.fits(&scene, start.position()));
        // A short loop inside the first room.
        let c = room.centre();
        let path = [
            c,
            [c[0] + 0.8, c[1]],
            [c[0] + 0.8, c[1] + 0.6],
            [c[0], c[1] + 0.6],
        ];
        let trajectory = drive_path(&scene, &config.robot, start, &path, config.max_steps);
        let end = trajectory.last().unwrap().position();
        assert!(dist(end, path[3]) < 0.1, "the follower reaches the end: {end:?}");
        let keys = keyframes(&trajectory, &config);
        assert!(keys.len() >= 6, "{} keyframes", keys.len());
        let recording = record_teach(&scene, &keys, &config);
        assert_eq!(recording.run.frame_count(), keys.len());
        assert!(recording.run.validate().is_ok());
        assert!(
            recording.run.pairs.iter().all(|p| !p.matches.is_empty()),
            "consecutive keyframes overlap"
        );
        let map = mnav_core::PixelMap::build(&recording.run, &mnav_core::BuildOptions::default()).unwrap();
        assert!(map.node_count() > 100);
    }
}
