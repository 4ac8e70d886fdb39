//! What a learnt controller sees and learns from in the simulator: the map built from an episode's
//! teach run, the WayPixel costmap of the robot's current view (oracle localisation, oracle matches),
//! its object-level (WayObject) abstraction, and ground-truth waypoints from the geodesic shortest
//! path.
//!
//! - Map: the teach keyframes kept for the task are rendered and matched by the oracle (with the
//!   teach configuration's noise preset) and built into a [`PixelMap`] with default options.
//! - Goal region: the goal object's pixels in the last map frame when the task names an object (Alt
//!   Goal); otherwise the floor pixels within [`GOAL_REGION_RADIUS`] of the goal point, in the map
//!   frame that sees most of them.
//! - Localisation (the published evaluation's oracle, with a larger submap): the
//!   [`CANDIDATE_FRAMES`] map frames nearest the robot's position are matched with the current view;
//!   the planner keeps the one with the least median bridged cost (Eq. 4) among those sharing
//!   enough of the view ([`mnav_core::REFERENCE_MATCH_SHARE`]).
//! - Labels: [`WAYPOINTS`] points every [`WAYPOINT_SPACING`] metres along the shortest path, in the
//!   robot's frame (x forward, y left, in spacing units) with the path's relative heading.

use mnav_core::{
    BuildOptions, CoreError, Goal, NodeCosts, Pixel, PixelMap, Query, ReferenceMatches, WayPixelCostmap,
    Waypoint,
};

use crate::episode::EpisodeSetup;
use crate::geodesic::DistanceField;
use crate::oracle::{View, oracle_matches};
use crate::render::{Frame, Pose2, Renderer, camera_to_world};
use crate::scene::Scene;
use crate::teach::{TeachConfig, TeachRecording, record_teach};

/// Map frames matched against the current view. The published oracle takes 8 (2 × radius 4); twice
/// that lets a robot driving the route backwards (Reverse) find the map frames a few metres toward
/// the goal, which look back at what it sees (Reverse SPL about doubles; the trade-offs on the other
/// tasks are measured in `weights/README.md`).
pub const CANDIDATE_FRAMES: usize = 16;
/// Floor points this close to the goal point (metres, horizontally) form the goal region.
pub const GOAL_REGION_RADIUS: f32 = 0.5;
/// Waypoints of a label rollout.
pub const WAYPOINTS: usize = 10;
/// Metres between label waypoints (the published `metric_waypoint_spacing`).
pub const WAYPOINT_SPACING: f32 = 0.2;

/// Errors of building an episode's navigation map.
#[derive(Debug, thiserror::Error)]
pub enum NavigationError {
    #[error("the episode keeps no teach keyframe")]
    NoKeyframes,
    #[error("no map frame sees the goal (object {instance:?}, point {point:?})")]
    GoalNotSeen { instance: Option<u32>, point: [f32; 2] },
    #[error(transparent)]
    Core(#[from] CoreError),
}

/// The map of one episode and the costs of its nodes to the goal.
#[derive(Debug)]
pub struct NavigationMap {
    pub recording: TeachRecording,
    pub map: PixelMap,
    pub costs: NodeCosts,
    pub goal: Goal,
    config: TeachConfig,
    /// Map frames matched against each view ([`CANDIDATE_FRAMES`] unless set).
    submap: usize,
}

/// One costed view.
#[derive(Debug, Clone)]
pub struct CostedView {
    pub costmap: WayPixelCostmap,
    /// The view's own pointmap (with the noise preset's errors), which the costs were bridged over.
    pub pointmap: mnav_core::Pointmap,
    /// The map frame the costs came through (least median), and the candidates tried.
    pub reference_frame: u32,
    pub candidates: Vec<u32>,
}

impl NavigationMap {
    /// Records the episode's teach keyframes, builds the map and plans to the goal.
    pub fn build(scene: &Scene, setup: &EpisodeSetup, config: &TeachConfig) -> Result<Self, NavigationError> {
        let keys = &setup.teach_keyframes[..setup.map_frames.min(setup.teach_keyframes.len())];
        if keys.is_empty() {
            return Err(NavigationError::NoKeyframes);
        }
        Self::from_recording(record_teach(scene, keys, config), setup, config)
    }

    /// The map of an episode's recorded keyframes (matched by any matcher): its matches verified
    /// when `config` says so, the graph built with default options, planned to the goal region of
    /// the episode's goal.
    pub fn from_recording(
        mut recording: TeachRecording,
        setup: &EpisodeSetup,
        config: &TeachConfig,
    ) -> Result<Self, NavigationError> {
        if config.verify {
            recording.run.verify_matches(&mnav_core::VerifyOptions::default());
        }
        let map = PixelMap::build(&recording.run, &BuildOptions::default())?;
        let goal = goal_region(
            &recording,
            config,
            setup.goal,
            setup.goal_floor,
            setup.goal_instance,
        )
        .ok_or(NavigationError::GoalNotSeen {
            instance: setup.goal_instance,
            point: setup.goal,
        })?;
        Self::from_parts(recording, map, goal, config)
    }

    /// A map built elsewhere (the server's mapping jobs) with its recording, planned to `goal`.
    pub fn from_parts(
        recording: TeachRecording,
        map: PixelMap,
        goal: Goal,
        config: &TeachConfig,
    ) -> Result<Self, NavigationError> {
        let costs = map.plan(&goal, recording.run.pointmaps.get(goal.frame as usize))?;
        Ok(Self {
            recording,
            map,
            costs,
            goal,
            config: *config,
            submap: CANDIDATE_FRAMES,
        })
    }

    /// Localises over the `frames` map frames nearest the robot instead (at least 1; the published
    /// oracle uses 8).
    pub fn with_submap(mut self, frames: usize) -> Self {
        self.submap = frames.max(1);
        self
    }

    /// The teach configuration the map was recorded with (camera, noise, match stride).
    pub fn config(&self) -> &TeachConfig {
        &self.config
    }

    /// The map frames nearest `pose`'s position, nearest first.
    pub fn candidates(&self, pose: &Pose2) -> Vec<u32> {
        let mut order: Vec<(f32, u32)> = self
            .recording
            .poses
            .iter()
            .enumerate()
            .map(|(i, p)| ((p.x - pose.x).hypot(p.z - pose.z), i as u32))
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        order.into_iter().take(self.submap).map(|(_, i)| i).collect()
    }

    /// The WayPixel costmap of `frame`, rendered at `pose`; `index` seeds the noise of this view.
    pub fn costmap(&self, frame: &Frame, pose: &Pose2, index: u64) -> Result<CostedView, CoreError> {
        self.costmap_with(frame, pose, index, &mnav_core::CpuMinPlus)
    }

    /// [`Self::costmap`] with the min-plus distances computed by `backend` (a GPU, say).
    pub fn costmap_with(
        &self,
        frame: &Frame,
        pose: &Pose2,
        index: u64,
        backend: &dyn mnav_core::MinPlusBackend,
    ) -> Result<CostedView, CoreError> {
        let camera = self.config.camera;
        let (pointmap, _) = self.config.noise.pointmap(frame, &camera, index);
        let candidates = self.candidates(pose);
        let query_view = View {
            frame,
            pose: *pose,
            camera,
        };
        let references: Vec<ReferenceMatches> = candidates
            .iter()
            .enumerate()
            .map(|(k, &c)| {
                let map_view = View {
                    frame: &self.recording.frames[c as usize],
                    pose: self.recording.poses[c as usize],
                    camera,
                };
                let exact = oracle_matches(&query_view, &map_view, self.config.match_stride);
                let seed = index
                    .wrapping_mul(self.submap as u64 + 1)
                    .wrapping_add(k as u64 + 1);
                let matches = self
                    .config
                    .noise
                    .matches(exact, camera.width, camera.height, seed);
                ReferenceMatches { frame: c, matches }
            })
            .collect();
        let verify = self.config.verify.then(mnav_core::VerifyOptions::default);
        let (result, pointmap) = Query { pointmap, references }.costmap(
            &self.map,
            &self.recording.run.pointmaps,
            &self.costs,
            verify.as_ref(),
            backend,
        )?;
        Ok(CostedView {
            costmap: result.costmap,
            pointmap,
            reference_frame: result.reference_frame,
            candidates,
        })
    }

    /// Renders the view at `pose` into `frame` and costs it.
    pub fn observe(
        &self,
        scene: &Scene,
        renderer: &mut Renderer,
        frame: &mut Frame,
        pose: &Pose2,
        index: u64,
    ) -> Result<CostedView, CoreError> {
        renderer.render(scene, &self.config.camera, pose, frame);
        self.costmap(frame, pose, index)
    }
}

/// The goal region of an episode in its recorded map frames (see the module notes); `floor` is the
/// floor's height at `point`.
pub fn goal_region(
    recording: &TeachRecording,
    config: &TeachConfig,
    point: [f32; 2],
    floor: f32,
    instance: Option<u32>,
) -> Option<Goal> {
    let camera = config.camera;
    let (w, h) = (camera.width, camera.height);
    let last = recording.frames.len().checked_sub(1)?;
    if let Some(id) = instance {
        let pixels: Vec<Pixel> = (0..h)
            .flat_map(|y| (0..w).map(move |x| Pixel { x, y }))
            .filter(|p| recording.frames[last].instance[(p.y * w + p.x) as usize] == id)
            .collect();
        if !pixels.is_empty() {
            return Some(Goal {
                frame: last as u32,
                pixels,
            });
        }
    }
    let mut best: Option<Goal> = None;
    for (i, (frame, pose)) in recording.frames.iter().zip(&recording.poses).enumerate() {
        let pointmap = frame.pointmap(&camera);
        let pixels: Vec<Pixel> = (0..h)
            .flat_map(|y| (0..w).map(move |x| Pixel { x, y }))
            .filter(|&p| {
                pointmap.get(p).is_some_and(|c| {
                    let world = camera_to_world(pose, frame.eye, &c);
                    world[1] < floor + 0.05
                        && (world[0] - point[0]).hypot(world[2] - point[1]) <= GOAL_REGION_RADIUS
                })
            })
            .collect();
        if pixels.len() > best.as_ref().map_or(0, |g| g.pixels.len()) {
            best = Some(Goal {
                frame: i as u32,
                pixels,
            });
        }
    }
    best
}

/// Ground-truth rollout from `pose` along the shortest path to the field's goal: `[x, y, cos, sin]`
/// per waypoint (x forward, y left, in [`WAYPOINT_SPACING`] units; heading of the path relative to
/// the robot, positive to the left), and the remaining geodesic distance in metres. Waypoints past the
/// goal stay at the goal with the last heading.
/// Length of a polyline in metres.
pub fn path_length(path: &[[f32; 2]]) -> f32 {
    path.windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

pub fn waypoint_labels(field: &DistanceField, pose: &Pose2) -> Option<([Waypoint; WAYPOINTS], f32)> {
    let path = field.path_from(pose.position())?;
    let distance = field.distance_from(pose.position())?;
    let f = pose.forward();
    let left = [f[1], -f[0]];
    let mut out = [Waypoint::default(); WAYPOINTS];
    let mut heading = 0f32;
    for (i, slot) in out.iter_mut().enumerate() {
        let s = (i + 1) as f32 * WAYPOINT_SPACING;
        let (p, tangent) = point_along(&path, s);
        if let Some(t) = tangent {
            // World heading of the tangent as a yaw; turning left lowers yaw in this world.
            let yaw = t[1].atan2(t[0]);
            heading = crate::robot::wrap_angle(pose.yaw - yaw);
        }
        let d = [p[0] - pose.x, p[1] - pose.z];
        *slot = Waypoint::new(
            (d[0] * f[0] + d[1] * f[1]) / WAYPOINT_SPACING,
            (d[0] * left[0] + d[1] * left[1]) / WAYPOINT_SPACING,
            heading.cos(),
            heading.sin(),
        );
    }
    Some((out, distance))
}

/// The point `s` metres along a polyline (clamped to its end) and the unit direction of the segment
/// it lies on (`None` for a path of one point).
pub fn point_along(path: &[[f32; 2]], s: f32) -> ([f32; 2], Option<[f32; 2]>) {
    let mut remaining = s;
    let mut direction = None;
    for w in path.windows(2) {
        let seg = [w[1][0] - w[0][0], w[1][1] - w[0][1]];
        let len = seg[0].hypot(seg[1]);
        if len <= 0.0 {
            continue;
        }
        direction = Some([seg[0] / len, seg[1] / len]);
        if remaining <= len {
            let t = remaining / len;
            return ([w[0][0] + seg[0] * t, w[0][1] + seg[1] * t], direction);
        }
        remaining -= len;
    }
    (path.last().copied().unwrap_or([0.0; 2]), direction)
}

/// The WayObject abstraction of a costmap: each instance seen in `frame` gets one cost, the median of
/// its pixels' WayPixel costs (+inf when none is finite). Returns `(instance, cost)` sorted by id.
pub fn object_costs(frame: &Frame, costmap: &WayPixelCostmap) -> Vec<(u32, f32)> {
    let mut per_instance: std::collections::BTreeMap<u32, Vec<f32>> = std::collections::BTreeMap::new();
    for (&id, &c) in frame.instance.iter().zip(&costmap.costs) {
        if id != 0 {
            per_instance.entry(id).or_default().push(c);
        }
    }
    per_instance
        .into_iter()
        .map(|(id, costs)| (id, mnav_core::costmap::median_cost(&costs)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{Task, setup_episode};
    use crate::geodesic::GeodesicMap;
    use crate::house::{HouseSize, procedural_house};

    /// An Imitate episode in a medium procedural house.
    fn imitate_episode() -> (TeachConfig, Scene, GeodesicMap, EpisodeSetup) {
        let config = TeachConfig::default();
        let scene = procedural_house(21, HouseSize::Medium);
        let robot = config.robot;
        let geodesics = crate::route::robot_geodesics(&scene, &robot);
        let setup = setup_episode(&scene, &geodesics, &config, Task::Imitate, 0).unwrap();
        (config, scene, geodesics, setup)
    }

    #[test]
    fn the_submap_is_the_nearest_map_frames() {
        let (config, scene, _, setup) = imitate_episode();
        let nav = NavigationMap::build(&scene, &setup, &config).unwrap();
        let pose = setup.start;
        let frames = nav.candidates(&pose);
        assert_eq!(frames.len(), CANDIDATE_FRAMES.min(nav.recording.poses.len()));
        let far = |i: &u32| {
            let p = nav.recording.poses[*i as usize];
            (p.x - pose.x).hypot(p.z - pose.z)
        };
        assert!(
            frames.windows(2).all(|w| far(&w[0]) <= far(&w[1])),
            "nearest first"
        );
        let farthest = frames.iter().map(far).fold(0.0, f32::max);
        let others = (0..nav.recording.poses.len() as u32).filter(|i| !frames.contains(i));
        assert!(others.map(|i| far(&i)).all(|d| d >= farthest));
        let nav = nav.with_submap(3);
        assert_eq!(nav.candidates(&pose), frames[..3]);
        assert_eq!(nav.with_submap(0).candidates(&pose), frames[..1]);
    }

    #[test]
    fn costmaps_fall_toward_the_goal() {
        let (config, scene, _, setup) = imitate_episode();
        let nav = NavigationMap::build(&scene, &setup, &config).unwrap();
        assert!(!nav.goal.pixels.is_empty());
        let mut renderer = Renderer::new();
        let mut frame = Frame::default();
        // Along the teach route the median cost of the view shrinks as the goal nears.
        let keys = &setup.teach_keyframes;
        let mut medians = Vec::new();
        for (i, pose) in keys.iter().enumerate().step_by((keys.len() / 5).max(1)) {
            let view = nav
                .observe(&scene, &mut renderer, &mut frame, pose, i as u64)
                .unwrap();
            assert_eq!(view.costmap.costs.len(), 320 * 240);
            assert!(view.candidates.contains(&view.reference_frame));
            medians.push(mnav_core::costmap::median_cost(&view.costmap.costs));
        }
        assert!(medians.len() >= 3);
        assert!(medians.first() > medians.last(), "{medians:?}");
        // Object costs: one per instance seen, finite for some.
        let view = nav
            .observe(&scene, &mut renderer, &mut frame, &keys[0], 99)
            .unwrap();
        let objects = object_costs(&frame, &view.costmap);
        assert!(objects.iter().any(|o| o.1.is_finite()));
    }

    /// The mast3r-like preset's wrong matches (5 % pointed at random pixels) between two teach
    /// keyframes fail the geometric verification; the right ones, with the preset's depth and scale
    /// errors, pass it.
    #[test]
    fn verification_drops_the_noise_presets_wrong_matches() {
        let (config, scene, _, setup) = imitate_episode();
        let noise = crate::oracle::NoiseModel {
            preset: crate::oracle::NoisePreset::Mast3rLike,
            seed: 5,
        };
        let camera = config.camera;
        let mut renderer = Renderer::new();
        let (mut fa, mut fb) = (Frame::default(), Frame::default());
        let (mut total, mut wrong, mut wrong_kept, mut right_dropped) = (0, 0, 0, 0);
        for k in 0..6 {
            let (pa, pb) = (setup.teach_keyframes[k], setup.teach_keyframes[k + 1]);
            renderer.render(&scene, &camera, &pa, &mut fa);
            renderer.render(&scene, &camera, &pb, &mut fb);
            let exact = oracle_matches(
                &View {
                    frame: &fa,
                    pose: pa,
                    camera,
                },
                &View {
                    frame: &fb,
                    pose: pb,
                    camera,
                },
                config.match_stride,
            );
            let right: std::collections::HashSet<(Pixel, Pixel)> = exact.iter().copied().collect();
            let noisy = noise.matches(exact, camera.width, camera.height, k as u64);
            let (a, _) = noise.pointmap(&fa, &camera, k as u64);
            let (b, _) = noise.pointmap(&fb, &camera, k as u64 + 1);
            let keep = mnav_core::verify_matches(&a, &b, &noisy, &mnav_core::VerifyOptions::default());
            total += noisy.len();
            for (m, kept) in noisy.iter().zip(&keep) {
                if right.contains(m) {
                    right_dropped += usize::from(!kept);
                } else {
                    wrong += 1;
                    wrong_kept += usize::from(*kept);
                }
            }
        }
        assert!(total > 1000 && wrong > 30, "{total} matches, {wrong} wrong");
        assert!(
            wrong_kept * 10 <= wrong,
            "{wrong_kept} of {wrong} wrong matches kept"
        );
        assert!(
            right_dropped * 50 <= total - wrong,
            "{right_dropped} of {} right matches dropped",
            total - wrong
        );
    }

    #[test]
    fn labels_follow_the_shortest_path() {
        let (_, _, geodesics, setup) = imitate_episode();
        let field = geodesics.distance_field(setup.goal).unwrap();
        let pose = setup.start;
        let (labels, distance) = waypoint_labels(&field, &pose).unwrap();
        assert!((distance - setup.shortest_path).abs() < 1e-3);
        // Consecutive waypoints are one spacing apart (in spacing units) until the goal.
        for w in labels.windows(2) {
            let step = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            assert!(step <= 1.0 + 1e-3, "{step}");
        }
        let first = labels[0].x.hypot(labels[0].y);
        assert!((first - 1.0).abs() < 1e-3, "{first}");
        for l in &labels {
            assert!((l.cos.hypot(l.sin) - 1.0).abs() < 1e-5);
        }
        // A robot facing the path's direction sees its first waypoint ahead; turned around, behind.
        // Turning left by the waypoint's bearing lowers the yaw by it.
        let ahead = Pose2 {
            yaw: pose.yaw - labels[0].y.atan2(labels[0].x),
            ..pose
        };
        let (l2, _) = waypoint_labels(&field, &ahead).unwrap();
        assert!(l2[0].x > 0.9 && l2[0].y.abs() < 0.1, "{:?}", l2[0]);
        let behind = Pose2 {
            yaw: ahead.yaw + std::f32::consts::PI,
            ..pose
        };
        let (l3, _) = waypoint_labels(&field, &behind).unwrap();
        assert!(l3[0].x < -0.9, "{:?}", l3[0]);
    }
}
