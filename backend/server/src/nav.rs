//! The navigation loop: each new camera frame goes through the navigation agent
//! ([`mnav_nav::Pipeline`]: localiser, WayPixel costmap, controller) and its command to the
//! arbiter; every stage's time, the waypoints and the costmap are published. The loop stops itself
//! at the goal (estimated cost to go below the tolerance) or when it makes no progress.
//!
//! It runs on its own thread: the network and the planner are CPU work that must not stall the
//! async runtime.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use mnav_core::{Goal, WayPixelCostmap};
use mnav_nav::localiser::goal_centroid;
use mnav_nav::mast3r::{Mast3rLocaliser, Mast3rService};
use mnav_nav::rgbd::RgbdLocaliser;
use mnav_nav::{CameraImage, Localiser, Method, OracleLocaliser, Pipeline, Sight, Step};
use mnav_protocol::StageSeconds;
use mnav_protocol::api::MapMatcher;
use mnav_protocol::api::{CostSample, NavigationState, NavigationStatus, Settings, Velocity};
use mnav_robot::link::{CameraFrame, RobotLink};
use mnav_robot::sim_node::ground_truth_pose;
use mnav_sim::navigation::NavigationMap;
use nalgebra::Isometry2;

use crate::control::Control;
use crate::maps::{LoadedMap, MapSource};
use crate::robot::RobotHub;

/// Navigation fails after this long without getting 0.25 m closer.
pub const NO_PROGRESS_TIMEOUT: Duration = Duration::from_secs(90);

/// What the loop publishes for each frame (besides its status).
#[derive(Debug)]
pub struct NavFrame {
    pub sequence: u64,
    /// When the camera frame the costmap was computed from was taken (Unix seconds).
    pub captured_at: f64,
    pub costmap: WayPixelCostmap,
}

/// Seconds of cost-to-go history kept for dashboards that open (or reload) mid-run.
pub const HISTORY_SECONDS: f64 = 60.0;

type FrameSink = Box<dyn Fn(NavFrame) + Send + Sync>;
type History = Arc<Mutex<std::collections::VecDeque<CostSample>>>;
type EventSink = Box<dyn Fn(&str, String) + Send + Sync>;

struct Running {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<()>,
}

/// The navigation loop and its status.
pub struct Navigator {
    status: Arc<Mutex<NavigationStatus>>,
    paused: Arc<AtomicBool>,
    running: Mutex<Option<Running>>,
    history: History,
    /// World position `[x, z]` of the active goal (simulated maps: for the floor plan and tests).
    goal_world: Arc<Mutex<Option<[f32; 2]>>>,
}

impl Default for Navigator {
    fn default() -> Self {
        Self {
            status: Arc::new(Mutex::new(idle_status())),
            history: Arc::default(),
            paused: Arc::new(AtomicBool::new(false)),
            running: Mutex::new(None),
            goal_world: Arc::new(Mutex::new(None)),
        }
    }
}

impl std::fmt::Debug for Navigator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Navigator")
            .field("status", &self.status())
            .finish()
    }
}

fn idle_status() -> NavigationStatus {
    NavigationStatus {
        state: NavigationState::Idle,
        map: None,
        goal: None,
        goal_name: None,
        frames: 0,
        cost_to_go: None,
        reference_frame: None,
        waypoints: Vec::new(),
        command: Velocity::default(),
        timings: StageSeconds::new(),
        costmap_max: None,
        rate_hz: 0.0,
        message: String::new(),
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Everything one navigation run needs.
pub struct NavRun {
    pub loaded: LoadedMap,
    pub goal: Goal,
    pub goal_id: i64,
    pub goal_name: String,
    pub settings: Arc<std::sync::RwLock<Settings>>,
    pub robot: Arc<RobotHub>,
    pub control: Arc<Control>,
    /// MASt3R (maps of real robots localise with it).
    pub mast3r: Option<Arc<Mast3rService>>,
    /// GPU or CPU for the costmaps.
    pub compute: Arc<crate::compute::Compute>,
    pub publish_frame: FrameSink,
    pub events: EventSink,
}

impl std::fmt::Debug for NavRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NavRun")
            .field("map", &self.loaded.row.public.id)
            .field("goal", &self.goal_id)
            .finish()
    }
}

impl Navigator {
    pub fn status(&self) -> NavigationStatus {
        lock(&self.status).clone()
    }

    /// The cost to go of the current (or last) run over the last [`HISTORY_SECONDS`].
    pub fn history(&self) -> Vec<CostSample> {
        lock(&self.history).iter().copied().collect()
    }

    pub fn goal_world(&self) -> Option<[f32; 2]> {
        *lock(&self.goal_world)
    }

    pub fn is_running(&self) -> bool {
        lock(&self.running)
            .as_ref()
            .is_some_and(|r| !r.thread.is_finished())
    }

    /// Starts navigating (stopping any run in progress).
    pub fn start(&self, run: NavRun) -> Result<()> {
        self.stop();
        let map_id = run.loaded.row.public.id;
        let matcher = run.loaded.row.public.matcher;
        let rgbd = run.loaded.rgbd;
        let (localiser, goal_world) = match run.loaded.source {
            MapSource::Sim {
                recording,
                config,
                scene,
                scene_source,
            } => {
                let sim_live = run.robot.sim.as_ref().ok_or_else(|| {
                    anyhow!("map {map_id} was recorded in the simulator, but the robot is a real one")
                })?;
                if scene_source != sim_live.source {
                    anyhow::bail!(
                        "map {map_id} was recorded in scene {scene_source:?} but the simulated robot is in {:?}",
                        sim_live.source
                    );
                }
                let nav = NavigationMap::from_parts(recording, run.loaded.map, run.goal.clone(), &config)
                    .context("planning to the goal")?;
                match rgbd {
                    // The RGB-D matcher on the camera's frames; the simulator only places the goal
                    // on the floor plan.
                    Some(frames) => {
                        let world = goal_centroid(&nav, &nav.goal);
                        let localiser =
                            RgbdLocaliser::new(nav.map, nav.costs, nav.recording.run.pointmaps, frames);
                        (Box::new(localiser) as Box<dyn Localiser>, world)
                    }
                    None => {
                        let oracle = OracleLocaliser::new(nav, scene);
                        let world = oracle.goal_world();
                        (Box::new(oracle) as Box<dyn Localiser>, world)
                    }
                }
            }
            MapSource::Images { run: teach, images } => {
                let plan = |map: &mnav_core::PixelMap| {
                    map.plan(&run.goal, teach.pointmaps.get(run.goal.frame as usize))
                        .context("planning to the goal")
                };
                let localiser: Box<dyn Localiser> = match rgbd {
                    Some(frames) => {
                        let costs = plan(&run.loaded.map)?;
                        Box::new(RgbdLocaliser::new(run.loaded.map, costs, teach.pointmaps, frames))
                    }
                    None => {
                        let service = run.mast3r.clone().ok_or_else(|| {
                            anyhow!("map {map_id} was matched by MASt3R: start the server with --mast3r-weights to navigate it")
                        })?;
                        let costs = plan(&run.loaded.map)?;
                        let dir = run.loaded.row.dir.clone();
                        Box::new(
                            Mast3rLocaliser::new(run.loaded.map, costs, teach, &images, service)
                                .context("preparing the map's images for MASt3R")?
                                .with_stored_encodings(dir),
                        )
                    }
                };
                (localiser, None)
            }
        };
        let method = Method::from(lock_read(&run.settings).controller);
        let pipeline = Pipeline::new(localiser, method)?.with_compute(run.compute.clone());
        if pipeline.reachable_nodes() == 0 {
            anyhow::bail!("no map node can reach goal {}: pick another goal", run.goal_id);
        }
        *lock(&self.goal_world) = goal_world;
        {
            let mut status = lock(&self.status);
            *status = idle_status();
            status.state = NavigationState::Running;
            status.map = Some(map_id);
            status.goal = Some(run.goal_id);
            status.goal_name = Some(run.goal_name.clone());
            status.message = format!("navigating with {method} ({matcher} matcher)");
        }
        lock(&self.history).clear();
        self.paused.store(false, Ordering::Relaxed);
        let stop = Arc::new(AtomicBool::new(false));
        let worker = Worker {
            pipeline,
            needs_ground_truth: matcher == MapMatcher::Oracle,
            settings: run.settings,
            robot: run.robot,
            control: run.control,
            status: self.status.clone(),
            history: self.history.clone(),
            paused: self.paused.clone(),
            stop: stop.clone(),
            publish_frame: run.publish_frame,
            events: run.events,
        };
        let thread = std::thread::Builder::new()
            .name("navigation".into())
            .spawn(move || worker.run())
            .context("starting the navigation thread")?;
        *lock(&self.running) = Some(Running { stop, thread });
        Ok(())
    }

    pub fn pause(&self, paused: bool) -> Result<()> {
        if !self.is_running() {
            anyhow::bail!("navigation is not running");
        }
        self.paused.store(paused, Ordering::Relaxed);
        lock(&self.status).state = if paused {
            NavigationState::Paused
        } else {
            NavigationState::Running
        };
        Ok(())
    }

    /// Stops the run in progress (if any) and waits for its thread.
    pub fn stop(&self) {
        let running = lock(&self.running).take();
        if let Some(r) = running {
            r.stop.store(true, Ordering::Relaxed);
            if r.thread.join().is_err() {
                tracing::warn!("the navigation thread panicked");
            }
            let mut status = lock(&self.status);
            if matches!(status.state, NavigationState::Running | NavigationState::Paused) {
                status.state = NavigationState::Stopped;
                status.message = "stopped by the operator".into();
            }
        }
    }
}

fn lock_read(settings: &std::sync::RwLock<Settings>) -> Settings {
    settings
        .read()
        .map(|s| s.clone())
        .unwrap_or_else(|p| p.into_inner().clone())
}

struct Worker {
    pipeline: Pipeline,
    /// The oracle localises at the frame's ground-truth pose.
    needs_ground_truth: bool,
    settings: Arc<std::sync::RwLock<Settings>>,
    robot: Arc<RobotHub>,
    control: Arc<Control>,
    status: Arc<Mutex<NavigationStatus>>,
    history: History,
    paused: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    publish_frame: FrameSink,
    events: EventSink,
}

/// Why a run ended.
enum End {
    Reached(f64),
    Failed(String),
    Stopped,
}

impl Worker {
    fn run(mut self) {
        let end = self.drive();
        self.control.clear_autonomy();
        let mut status = lock(&self.status);
        match end {
            End::Reached(cost) => {
                status.state = NavigationState::Reached;
                status.message = format!("goal reached (estimated {cost:.2} m to go)");
                (self.events)("info", status.message.clone());
            }
            End::Failed(reason) => {
                status.state = NavigationState::Failed;
                status.message = reason.clone();
                (self.events)("error", format!("navigation failed: {reason}"));
            }
            End::Stopped => {}
        }
    }

    fn drive(&mut self) -> End {
        let robot = self.robot.clone();
        // Commands are per camera frame: the simulator's rate, or 10 Hz for a real camera.
        let rate = robot.sim.as_ref().map_or(10.0, |s| f64::from(s.rate.rate_hz));
        let mut sequence = self.robot.link.frame_sequence();
        let mut recent: std::collections::VecDeque<Instant> = Default::default();
        let mut best = f64::INFINITY;
        let mut improved_at = Instant::now();
        let mut last_odometry: Option<Isometry2<f64>> = None;
        while !self.stop.load(Ordering::Relaxed) {
            let frame = match self
                .robot
                .link
                .wait_for_frame(sequence, Duration::from_millis(200))
            {
                Ok(Some(f)) if f.sequence > sequence => f,
                Ok(_) => continue,
                Err(e) => return End::Failed(format!("camera: {e}")),
            };
            sequence = frame.sequence;
            let now = Instant::now();
            if self.paused.load(Ordering::Relaxed)
                || self.control.estopped()
                || self.control.teleop_active(now)
            {
                self.control.clear_autonomy();
                // The time an operator holds the robot is not a lack of progress.
                improved_at = now;
                continue;
            }
            let settings = lock_read(&self.settings);
            let odometry = self.robot.link.odometry().map(|o| o.pose());
            let moved = match (odometry, last_odometry) {
                (Some(now), Some(before)) => {
                    Some((now.translation.vector - before.translation.vector).norm())
                }
                _ => None,
            };
            last_odometry = odometry;
            // The simulator publishes each frame's ground-truth pose with it (the oracle
            // localises there); for the oracle a simulated frame that came without one is
            // skipped.
            let ground_truth = frame.ground_truth.as_ref().map(ground_truth_pose);
            if self.needs_ground_truth && robot.sim.is_some() && ground_truth.is_none() {
                continue;
            }
            let sight = Sight {
                image: Some(camera_image(&frame)),
                ground_truth,
            };
            let step = self.pipeline.step(&sight, moved, rate, settings.goal_tolerance);
            if step.reached {
                let estimate = step.estimate.unwrap_or(0.0);
                self.publish(&frame, step, &recent);
                return End::Reached(estimate);
            }
            if let Err(e) = self.control.autonomy(step.command, Instant::now()) {
                return End::Failed(e.to_string());
            }
            recent.push_back(now);
            while recent.len() > 20 {
                recent.pop_front();
            }
            if let Some(c) = step.estimate
                && c < best - 0.25
            {
                best = c;
                improved_at = now;
            }
            if now.duration_since(improved_at) > NO_PROGRESS_TIMEOUT {
                return End::Failed(format!(
                    "no progress for {} s (best estimate {best:.2} m to go)",
                    NO_PROGRESS_TIMEOUT.as_secs()
                ));
            }
            self.publish(&frame, step, &recent);
        }
        End::Stopped
    }

    fn publish(&self, frame: &CameraFrame, step: Step, recent: &std::collections::VecDeque<Instant>) {
        let captured_at = frame.captured_at();
        if let Some(cost) = step.estimate {
            let mut history = lock(&self.history);
            history.push_back(CostSample { t: captured_at, cost });
            while history
                .front()
                .is_some_and(|s| s.t < captured_at - HISTORY_SECONDS)
            {
                history.pop_front();
            }
        }
        {
            let mut status = lock(&self.status);
            status.frames += 1;
            status.costmap_max = step
                .costmap
                .as_ref()
                .map(|c| {
                    c.costs
                        .iter()
                        .copied()
                        .filter(|v| v.is_finite())
                        .fold(0f32, f32::max)
                })
                .map(f64::from)
                .or(status.costmap_max);
            status.timings = step.timings;
            status.cost_to_go = step.estimate.or(status.cost_to_go);
            status.reference_frame = step.reference.or(status.reference_frame);
            status.waypoints = step.waypoints.iter().map(|w| w.to_array()).collect();
            status.command = step.command;
            status.rate_hz = match (recent.front(), recent.back()) {
                (Some(a), Some(b)) if recent.len() > 1 && b > a => {
                    (recent.len() - 1) as f64 / b.duration_since(*a).as_secs_f64()
                }
                _ => 0.0,
            };
        }
        if let Some(costmap) = step.costmap {
            (self.publish_frame)(NavFrame {
                sequence: frame.sequence,
                captured_at,
                costmap,
            });
        }
    }
}

/// The camera frame as the navigation agent reads it.
fn camera_image(frame: &CameraFrame) -> CameraImage<'_> {
    CameraImage {
        rgb: &frame.rgb,
        width: frame.width,
        height: frame.height,
        hfov: frame
            .intrinsics
            .map(|k| 2.0 * (f64::from(k.width) / (2.0 * k.fx)).atan()),
        intrinsics: frame.intrinsics.map(|k| [k.fx, k.fy, k.cx, k.cy]),
        depth: frame.depth.as_deref(),
    }
}
