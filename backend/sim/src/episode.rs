//! Episodes of the published evaluation protocol: tasks, start states, the oracle stop and metrics.
//!
//! A teach route is driven first. Then, per task (as in the published ObjectReact / MASt3R-Nav code):
//! - **Imitate**: the goal is the end of the teach route; start at the teach state whose geodesic
//!   distance to the goal is closest to 5 m.
//! - **Alt Goal**: the goal is an object seen from the route but never driven to (its nearest free point
//!   is at least 1.5 m from the route); the map ends at the frame that sees it best; start 5 m away.
//! - **Shortcut**: the teach route detours to such an object and then goes on to its end, the goal;
//!   start on the detour 8 m from the goal, so the shortest way skips the rest of the detour.
//! - **Reverse**: the goal is the first teach state at least 1 m (geodesic) from the route's start;
//!   start 6 m from it, facing back along the route.
//!
//! The episode succeeds when the geodesic distance to the goal is at most 1 m, checked before every
//! step (oracle stop), within 300 steps.

use std::str::FromStr;

use mnav_protocol::api::Velocity;
use serde::{Deserialize, Serialize};

use crate::geodesic::GeodesicMap;
use crate::metrics::{EpisodeMetrics, EpisodeOutcome};
use crate::render::{CameraSpec, Frame, Pose2, Renderer};
use crate::robot::{RobotSpec, wrap_angle};
use crate::route::{free_point_near, route_planner, teach_route};
use crate::scene::Scene;
use crate::teach::{LOOKAHEAD, TeachConfig, drive_path, keyframes, pursue};

/// The four tasks of the paper's Table I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    Imitate,
    AltGoal,
    Shortcut,
    Reverse,
}

impl Task {
    pub const ALL: [Task; 4] = [Task::Imitate, Task::AltGoal, Task::Shortcut, Task::Reverse];

    pub fn name(&self) -> &'static str {
        match self {
            Task::Imitate => "imitate",
            Task::AltGoal => "alt-goal",
            Task::Shortcut => "shortcut",
            Task::Reverse => "reverse",
        }
    }

    /// Whether the goal is an object the operator picked (and the goal point a free spot beside it).
    pub fn goal_is_object(&self) -> bool {
        *self == Task::AltGoal
    }

    /// Geodesic distance from the goal at which the start is chosen (published protocol).
    pub fn start_distance(&self) -> f32 {
        match self {
            Task::Imitate | Task::AltGoal => 5.0,
            Task::Shortcut => 8.0,
            Task::Reverse => 6.0,
        }
    }
}

impl FromStr for Task {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("unknown task {s:?} (expected imitate, alt-goal, shortcut or reverse)"))
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why an episode could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("{scene}: no teach route between rooms was found")]
    NoRoute { scene: String },
    #[error("{scene}: no object is seen from the route without being visited (alt-goal / shortcut need one)")]
    NoAltGoal { scene: String },
    #[error("{scene}: the goal cannot be reached from the teach route")]
    Unreachable { scene: String },
}

/// Protocol constants.
pub const SUCCESS_DISTANCE: f32 = 1.0;
pub const MAX_STEPS: usize = 300;
/// A failed episode whose robot ended this close (metres, robot centre to footprint) to the goal
/// object counts as having reached the object but not the goal point beside it (see
/// [`EpisodeSummary::at_goal_object`]); the robot's radius is 0.2 m, so this is "touching or nearly".
pub const AT_OBJECT_DISTANCE: f32 = 0.6;

/// Everything an episode needs, before any controller acts.
#[derive(Debug, Clone)]
pub struct EpisodeSetup {
    pub task: Task,
    /// Every pose of the teach drive, and its keyframes (what a map is built from).
    pub teach_trajectory: Vec<Pose2>,
    pub teach_keyframes: Vec<Pose2>,
    /// Keyframes kept in the map (Alt Goal truncates the map at the goal's best view).
    pub map_frames: usize,
    /// The navigable goal point, and the object it belongs to (if any).
    pub goal: [f32; 2],
    pub goal_instance: Option<u32>,
    /// The floor's height at the goal point ([`Scene::floor_height`]).
    pub goal_floor: f32,
    pub start: Pose2,
    /// Geodesic distance from the start to the goal.
    pub shortest_path: f32,
}

/// Teach routes [`setup_episode`] tries before it gives up on an episode.
pub const ROUTE_ATTEMPTS: u64 = 4;

/// Sets up an episode of `task` in `scene`, deterministic for `seed`. When the route of `seed`
/// cannot make the task (no other object seen for Alt Goal and Shortcut, no route), the routes of
/// `seed + k · 0x9e37_79b9` for `k` up to [`ROUTE_ATTEMPTS`] are tried in turn, so an episode that
/// `seed` sets up is the same as with a single attempt; the last error is returned.
pub fn setup_episode(
    scene: &Scene,
    geodesics: &GeodesicMap,
    config: &TeachConfig,
    task: Task,
    seed: u64,
) -> Result<EpisodeSetup, EpisodeError> {
    let mut last = None;
    for k in 0..ROUTE_ATTEMPTS {
        match setup_on_route(
            scene,
            geodesics,
            config,
            task,
            seed.wrapping_add(k.wrapping_mul(0x9e37_79b9)),
        ) {
            Ok(setup) => return Ok(setup),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or(EpisodeError::NoRoute {
        scene: scene.name.clone(),
    }))
}

/// One attempt of [`setup_episode`], on the teach route of `seed`.
fn setup_on_route(
    scene: &Scene,
    geodesics: &GeodesicMap,
    config: &TeachConfig,
    task: Task,
    seed: u64,
) -> Result<EpisodeSetup, EpisodeError> {
    let robot = &config.robot;
    let planner = route_planner(scene, robot);
    let no_route = || EpisodeError::NoRoute {
        scene: scene.name.clone(),
    };
    let (route_start, route) = teach_route(scene, &planner, robot, seed, 3).ok_or_else(no_route)?;
    let mut trajectory = drive_path(scene, robot, route_start, &route, config.max_steps);
    let (goal, goal_instance, map_frames_hint) = match task {
        Task::Imitate => (end_of(&trajectory), None, None),
        Task::Reverse => {
            let origin = trajectory[0].position();
            let goal = trajectory
                .iter()
                .map(|p| p.position())
                .find(|&p| geodesics.distance(origin, p).is_some_and(|d| d >= 1.0))
                .ok_or_else(no_route)?;
            (goal, None, None)
        }
        Task::AltGoal | Task::Shortcut => {
            let keys = keyframes(&trajectory, config);
            let (instance, point, frame) = alt_goal(scene, &keys, &trajectory, &config.camera, robot)
                .ok_or_else(|| EpisodeError::NoAltGoal {
                    scene: scene.name.clone(),
                })?;
            if task == Task::Shortcut {
                // Teach again: start → the object → the route's end; the goal is the end.
                let end = end_of(&trajectory);
                let mut detour = planner.path(route_start.position(), point).ok_or_else(no_route)?;
                let onward = planner.path(point, end).ok_or_else(no_route)?;
                detour.extend(onward.into_iter().skip(1));
                trajectory = drive_path(scene, robot, route_start, &detour, config.max_steps);
                (end_of(&trajectory), None, None)
            } else {
                (point, Some(instance), Some(frame))
            }
        }
    };
    let teach_keyframes = keyframes(&trajectory, config);
    let map_frames = map_frames_hint.map_or(teach_keyframes.len(), |f| (f + 1).min(teach_keyframes.len()));
    let unreachable = || EpisodeError::Unreachable {
        scene: scene.name.clone(),
    };
    let field = geodesics.distance_field(goal).ok_or_else(unreachable)?;
    // Start: the teach state (within the mapped part) whose geodesic distance is closest to the
    // task's distance; Reverse faces back along the route.
    let mapped_until = match map_frames_hint {
        Some(_) => last_mapped_pose(&trajectory, &teach_keyframes, map_frames),
        None => None,
    }
    .unwrap_or(trajectory.len() - 1);
    let wanted = task.start_distance();
    let (start, shortest_path) = trajectory[..=mapped_until]
        .iter()
        .filter_map(|p| field.distance_from(p.position()).map(|d| (*p, d)))
        .min_by(|a, b| (a.1 - wanted).abs().total_cmp(&(b.1 - wanted).abs()))
        .ok_or_else(unreachable)?;
    let start = if task == Task::Reverse {
        Pose2 {
            yaw: wrap_angle(start.yaw + std::f32::consts::PI),
            ..start
        }
    } else {
        start
    };
    Ok(EpisodeSetup {
        task,
        teach_trajectory: trajectory,
        teach_keyframes,
        map_frames,
        goal,
        goal_instance,
        goal_floor: scene.floor_height(goal),
        start,
        shortest_path,
    })
}

/// Index in `trajectory` of the last of the first `map_frames` keyframes (the last pose a map of
/// them covers); `None` when there is none.
fn last_mapped_pose(trajectory: &[Pose2], keyframes: &[Pose2], map_frames: usize) -> Option<usize> {
    let last = keyframes.get(map_frames.checked_sub(1)?)?;
    trajectory.iter().position(|p| p == last)
}

impl EpisodeSetup {
    /// Index in [`Self::teach_trajectory`] of the last pose the episode's map covers (its last
    /// kept keyframe; Alt Goal's map ends at the goal's best view).
    pub fn last_mapped_pose(&self) -> Option<usize> {
        last_mapped_pose(&self.teach_trajectory, &self.teach_keyframes, self.map_frames)
    }
}

fn end_of(trajectory: &[Pose2]) -> [f32; 2] {
    trajectory.last().map(|p| p.position()).unwrap_or([0.0; 2])
}

/// An object seen from the route (≥ 150 pixels in some keyframe at 80×60) whose nearest free point
/// is at least 1.5 m from every teach pose: its instance, goal point and best keyframe.
fn alt_goal(
    scene: &Scene,
    keys: &[Pose2],
    trajectory: &[Pose2],
    camera: &CameraSpec,
    robot: &RobotSpec,
) -> Option<(u32, [f32; 2], usize)> {
    let small = CameraSpec {
        width: 80,
        height: 60,
        ..*camera
    };
    let mut renderer = Renderer::new();
    let mut frame = Frame::default();
    let mut best: std::collections::BTreeMap<u32, (usize, usize)> = std::collections::BTreeMap::new();
    for (k, pose) in keys.iter().enumerate() {
        renderer.render(scene, &small, pose, &mut frame);
        let mut counts: std::collections::BTreeMap<u32, usize> = std::collections::BTreeMap::new();
        for &id in &frame.instance {
            *counts.entry(id).or_default() += 1;
        }
        for (id, n) in counts {
            let entry = best.entry(id).or_insert((0, k));
            if n > entry.0 {
                *entry = (n, k);
            }
        }
    }
    let mut candidates: Vec<(usize, u32, [f32; 2], usize)> = scene
        .goal_objects()
        .into_iter()
        .filter_map(|(instance, footprint)| {
            let &(pixels, frame) = best.get(&instance)?;
            if pixels < 150 {
                return None;
            }
            let point = free_point_near(scene, robot, footprint.centre())?;
            let far = trajectory
                .iter()
                .all(|p| (p.x - point[0]).hypot(p.z - point[1]) >= 1.5);
            far.then_some((pixels, instance, point, frame))
        })
        .collect();
    candidates.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    candidates.first().map(|c| (c.1, c.2, c.3))
}

/// What a controller sees each step.
#[derive(Debug)]
pub struct Observation<'a> {
    pub pose: Pose2,
    pub step: usize,
    pub setup: &'a EpisodeSetup,
}

impl Observation<'_> {
    /// Steps a second: an episode's steps are [`STEP_RATE_HZ`] apart.
    pub fn rate_hz(&self) -> f64 {
        STEP_RATE_HZ
    }

    /// The velocity of a command given per step (metres, radians).
    pub fn per_step(&self, linear: f32, angular: f32) -> Velocity {
        Velocity::from_step(linear, angular, STEP_RATE_HZ)
    }
}

/// Steps a second of an episode's robot (the simulated robot's default camera rate); the
/// published protocol's limits are per step ([`RobotSpec`]).
pub const STEP_RATE_HZ: f64 = 10.0;

/// Something that drives the robot: one velocity command per step (ROS conventions: forward m/s,
/// turn rad/s, positive left).
pub trait Controller {
    fn name(&self) -> &str;
    fn act(&mut self, observation: &Observation) -> Velocity;
    /// The controller's own estimate of the metres left to the goal, from what it saw at its last
    /// [`Self::act`] (`None` when it keeps none). The episode's oracle stop decides success, not this.
    fn cost_to_go(&self) -> Option<f32> {
        None
    }
}

/// Follows the geodesic shortest path to the goal: checks the metrics (SPL close to 1) and later
/// produces training labels. It plans with the route clearance, and falls back to the exact map when
/// tracking error has taken it inside that clearance.
#[derive(Debug)]
pub struct ExpertController<'a> {
    with_clearance: crate::geodesic::DistanceField<'a>,
    exact: crate::geodesic::DistanceField<'a>,
    robot: RobotSpec,
}

impl<'a> ExpertController<'a> {
    /// `planner` is a [`route_planner`] map and `geodesics` the exact map of the scene.
    pub fn new(
        planner: &'a GeodesicMap,
        geodesics: &'a GeodesicMap,
        goal: [f32; 2],
        robot: RobotSpec,
    ) -> Option<Self> {
        Some(Self {
            with_clearance: planner.distance_field(goal)?,
            exact: geodesics.distance_field(goal)?,
            robot,
        })
    }
}

impl Controller for ExpertController<'_> {
    fn name(&self) -> &str {
        "expert"
    }

    fn act(&mut self, observation: &Observation) -> Velocity {
        let p = observation.pose.position();
        let (linear, angular) = if let Some(path) = self.with_clearance.path_from(p) {
            pursue(&self.robot, &observation.pose, &path, LOOKAHEAD)
        } else if let Some(path) = self.exact.path_from(p) {
            // Inside the clearance: the exact path grazes obstacles, so aim close to cut no corner.
            pursue(
                &self.robot,
                &observation.pose,
                &path,
                2.0 * self.robot.max_linear_step,
            )
        } else {
            (0.0, 0.0)
        };
        observation.per_step(linear, angular)
    }
}

/// The result of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub task: Task,
    pub controller: String,
    pub success: bool,
    pub spl: f32,
    pub soft_spl: f32,
    pub spl_published: f32,
    pub soft_spl_published: f32,
    pub steps: usize,
    pub collisions: usize,
    pub path_length: f32,
    pub shortest_path: f32,
    pub final_distance: f32,
    /// Where the goal is an object (Alt Goal): distance from the robot's final position to the
    /// object's footprint, metres. The goal point is one free spot beside the object (its centre
    /// snapped to free space), so a robot can end against the object and still fail.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_object_distance: Option<f32>,
}

impl EpisodeSummary {
    /// A failure that ended at the goal object (within [`AT_OBJECT_DISTANCE`] of it) but more than
    /// [`SUCCESS_DISTANCE`] from its goal point: the robot found the object, on another side.
    pub fn at_goal_object(&self) -> bool {
        !self.success
            && self
                .final_object_distance
                .is_some_and(|d| d <= AT_OBJECT_DISTANCE)
    }
}

/// Runs an episode: oracle stop within [`SUCCESS_DISTANCE`], at most [`MAX_STEPS`] steps.
/// Returns the summary and every pose driven.
pub fn run_episode(
    scene: &Scene,
    geodesics: &GeodesicMap,
    robot: &RobotSpec,
    setup: &EpisodeSetup,
    controller: &mut dyn Controller,
) -> (EpisodeSummary, Vec<Pose2>) {
    let mut pose = setup.start;
    let mut driven = vec![pose];
    let mut path_length = 0.0;
    let mut collisions = 0;
    let mut steps = 0;
    // One field from the goal, then each step's distance is a cheap query.
    let field = geodesics.distance_field(setup.goal);
    let goal_distance = |p: [f32; 2]| {
        field
            .as_ref()
            .and_then(|f| f.distance_from(p))
            .unwrap_or(f32::INFINITY)
    };
    let mut distance = goal_distance(pose.position());
    while steps < MAX_STEPS && distance > SUCCESS_DISTANCE {
        let command = controller.act(&Observation {
            pose,
            step: steps,
            setup,
        });
        // The one conversion to the robot's per-step motion.
        let (linear, angular) = command.per_step(STEP_RATE_HZ);
        let outcome = robot.step(scene, &mut pose, linear, angular);
        path_length += outcome.moved;
        collisions += usize::from(outcome.collided);
        steps += 1;
        driven.push(pose);
        distance = goal_distance(pose.position());
    }
    let outcome = EpisodeOutcome {
        success: distance <= SUCCESS_DISTANCE,
        shortest_path: setup.shortest_path,
        path_length,
        final_distance: distance,
    };
    let EpisodeMetrics {
        spl,
        soft_spl,
        spl_published,
        soft_spl_published,
    } = outcome.metrics();
    let summary = EpisodeSummary {
        task: setup.task,
        controller: controller.name().to_string(),
        success: outcome.success,
        spl,
        soft_spl,
        spl_published,
        soft_spl_published,
        steps,
        collisions,
        path_length,
        shortest_path: setup.shortest_path,
        final_distance: distance,
        final_object_distance: setup.goal_instance.and_then(|instance| {
            scene
                .goal_objects()
                .into_iter()
                .find(|(i, _)| *i == instance)
                .map(|(_, footprint)| footprint.distance_to(pose.position()))
        }),
    };
    (summary, driven)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::{HouseSize, procedural_house};

    /// House 10000's first route shows no other object for Alt Goal (the evaluation dropped the
    /// episode): the next route that does is taken; an episode the first route sets up is kept.
    #[test]
    fn an_episode_the_first_route_cannot_make_takes_the_next_route() {
        let scene = procedural_house(10_000, HouseSize::Medium);
        let config = TeachConfig::default();
        let geodesics = crate::route::robot_geodesics(&scene, &config.robot);
        let first = setup_on_route(&scene, &geodesics, &config, Task::AltGoal, 0);
        assert!(matches!(first, Err(EpisodeError::NoAltGoal { .. })), "{first:?}");
        let setup = setup_episode(&scene, &geodesics, &config, Task::AltGoal, 0).unwrap();
        let k = (1..ROUTE_ATTEMPTS)
            .find(|k| setup_on_route(&scene, &geodesics, &config, Task::AltGoal, k * 0x9e37_79b9).is_ok())
            .unwrap();
        let again = setup_on_route(&scene, &geodesics, &config, Task::AltGoal, k * 0x9e37_79b9).unwrap();
        assert_eq!(setup.teach_trajectory, again.teach_trajectory);
        assert_eq!(setup.goal_instance, again.goal_instance);
        let imitate = setup_episode(&scene, &geodesics, &config, Task::Imitate, 0).unwrap();
        let single = setup_on_route(&scene, &geodesics, &config, Task::Imitate, 0).unwrap();
        assert_eq!(imitate.teach_trajectory, single.teach_trajectory);
    }

    #[test]
    fn a_failure_at_the_goal_object_is_told_from_other_failures() {
        let failed = EpisodeSummary {
            task: Task::AltGoal,
            controller: "test".into(),
            success: false,
            spl: 0.0,
            soft_spl: 0.4,
            spl_published: 0.0,
            soft_spl_published: 0.5,
            steps: MAX_STEPS,
            collisions: 80,
            path_length: 7.0,
            shortest_path: 5.0,
            final_distance: 1.6,
            final_object_distance: Some(0.21),
        };
        assert!(failed.at_goal_object());
        let elsewhere = EpisodeSummary {
            final_object_distance: Some(AT_OBJECT_DISTANCE + 0.01),
            ..failed.clone()
        };
        assert!(!elsewhere.at_goal_object());
        let no_object = EpisodeSummary {
            task: Task::Imitate,
            final_object_distance: None,
            ..failed.clone()
        };
        assert!(!no_object.at_goal_object());
        let succeeded = EpisodeSummary {
            success: true,
            ..failed
        };
        assert!(!succeeded.at_goal_object(), "a success is not a failure anywhere");
    }

    #[test]
    fn the_expert_solves_every_task_with_spl_near_one() {
        let config = TeachConfig::default();
        let robot = config.robot;
        let mut solved = 0;
        for seed in 0..3u64 {
            let scene = procedural_house(seed + 10, HouseSize::Medium);
            let geodesics = crate::route::robot_geodesics(&scene, &robot);
            let planner = route_planner(&scene, &robot);
            for task in Task::ALL {
                let Ok(setup) = setup_episode(&scene, &geodesics, &config, task, seed) else {
                    continue;
                };
                assert!(
                    setup.shortest_path > SUCCESS_DISTANCE,
                    "{task}: the start is not already at the goal"
                );
                let mut expert = ExpertController::new(&planner, &geodesics, setup.goal, robot).unwrap();
                let (summary, driven) = run_episode(&scene, &geodesics, &robot, &setup, &mut expert);
                assert!(summary.success, "{task} seed {seed}: {summary:?}");
                assert!(summary.spl > 0.85, "{task} seed {seed}: SPL {}", summary.spl);
                assert_eq!(driven.len(), summary.steps + 1);
                // The goal object's distance is reported exactly where the goal is an object; the
                // expert, at the goal point, is beside the object and so not a failure at it.
                assert_eq!(summary.final_object_distance.is_some(), task.goal_is_object());
                if let Some(d) = summary.final_object_distance {
                    assert!(
                        d < SUCCESS_DISTANCE + 0.6,
                        "{task} seed {seed}: {d} m from the object"
                    );
                }
                assert!(!summary.at_goal_object());
                // Deterministic.
                let again = setup_episode(&scene, &geodesics, &config, task, seed).unwrap();
                assert_eq!(again.start, setup.start);
                assert_eq!(again.goal, setup.goal);
                solved += 1;
            }
        }
        assert!(solved >= 9, "only {solved} of 12 episodes could be set up");
    }

    #[test]
    fn task_names_parse() {
        for t in Task::ALL {
            assert_eq!(t.name().parse::<Task>(), Ok(t));
        }
        assert!("explore".parse::<Task>().unwrap_err().contains("explore"));
    }
}
