//! The navigation loop, one camera frame at a time: localise (the simulator's oracle: the map
//! frames nearest the robot, matched with its view), WayPixel costmap (Eqs. 3–5), the controller
//! (PixelReact with the shipped weights, or the analytic baseline), the waypoint follower, and a
//! velocity command to the arbiter. Every stage is timed and published; the loop stops itself at
//! the goal (estimated cost to go below the tolerance) or when it makes no progress.
//!
//! It runs on its own thread: the network and the planner are CPU work that must not stall the
//! async runtime.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use mnav_control::{
    CostInput, FollowerConfig, PixelReactConfig, RecoveryConfig, StallRecovery, WaypointFollower,
    waypixel_goalness,
};
use mnav_core::{CpuMinPlus, Goal, MinPlusBackend, Pointmap, WayPixelCostmap};
use mnav_protocol::StageSeconds;
use mnav_protocol::api::{CostSample, NavigationState, NavigationStatus, Settings, Velocity};
use mnav_robot::link::{CameraFrame, RobotLink};
use mnav_sim::navigation::NavigationMap;
use mnav_sim::render::{Frame, Renderer, camera_to_world};

use super::control::Control;
use super::maps::{LoadedMap, MapSource};
use super::mast3r::Mast3rService;
use super::robot::RobotHub;
use crate::controllers::{BearingSteering, SEARCH_TURN, WaypointPredictor, lowest_cost_bearing};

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
    pub compute: Arc<super::compute::Compute>,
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
                let world = goal_world(&nav, &run.goal);
                (Localiser::oracle(nav, scene), world)
            }
            MapSource::Images { run: teach, images } => {
                let service = run.mast3r.clone().ok_or_else(|| {
                    anyhow!("map {map_id} was matched by MASt3R: start the server with --mast3r-weights to navigate it")
                })?;
                let costs = run
                    .loaded
                    .map
                    .plan(&run.goal, teach.pointmaps.get(run.goal.frame as usize))
                    .context("planning to the goal")?;
                let prepared = images
                    .iter()
                    .map(|(rgb, w, h)| service.prepare(rgb, *w, *h))
                    .collect::<Result<Vec<_>>>()?;
                (
                    Localiser::Mast3r(Box::new(Mast3rLocaliser {
                        map: run.loaded.map,
                        costs,
                        run: teach,
                        images: prepared,
                        service,
                        last: None,
                    })),
                    None,
                )
            }
        };
        if localiser.reachable_nodes() == 0 {
            anyhow::bail!("no map node can reach goal {}: pick another goal", run.goal_id);
        }
        *lock(&self.goal_world) = goal_world;
        let controller = lock_read(&run.settings).controller.clone();
        let pipeline = Pipeline::new(localiser, &controller)?.with_compute(run.compute.clone());
        {
            let mut status = lock(&self.status);
            *status = idle_status();
            status.state = NavigationState::Running;
            status.map = Some(map_id);
            status.goal = Some(run.goal_id);
            status.goal_name = Some(run.goal_name.clone());
            status.message = format!("navigating with {controller}");
        }
        lock(&self.history).clear();
        self.paused.store(false, Ordering::Relaxed);
        let stop = Arc::new(AtomicBool::new(false));
        let worker = Worker {
            pipeline,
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

/// The goal region's centroid on the floor plan.
fn goal_world(nav: &NavigationMap, goal: &Goal) -> Option<[f32; 2]> {
    let pointmap = nav.recording.run.pointmaps.get(goal.frame as usize)?;
    let pose = nav.recording.poses.get(goal.frame as usize)?;
    let height = nav.config().camera.mount_height;
    let (mut sx, mut sz, mut n) = (0f32, 0f32, 0f32);
    for p in &goal.pixels {
        if let Some(point) = pointmap.get(*p) {
            let w = camera_to_world(pose, height, &point);
            sx += w[0];
            sz += w[2];
            n += 1.0;
        }
    }
    (n > 0.0).then(|| [sx / n, sz / n])
}

/// How the loop knows where the robot is on the map.
enum Localiser {
    /// The simulator's oracle (the published evaluation's): the view rendered at the true pose,
    /// matched with the nearest map frames.
    Oracle {
        nav: Box<NavigationMap>,
        scene: Arc<mnav_sim::scene::Scene>,
        renderer: Renderer,
        frame: Frame,
        index: u64,
    },
    /// MASt3R: the camera frame matched with the submap around the last localisation.
    Mast3r(Box<Mast3rLocaliser>),
}

struct Mast3rLocaliser {
    map: mnav_core::PixelMap,
    costs: mnav_core::NodeCosts,
    run: mnav_core::TeachRun,
    images: Vec<mnav_matcher::PreparedImage>,
    service: Arc<Mast3rService>,
    /// The map frame with the most matches at the previous frame.
    last: Option<usize>,
}

/// Map frames matched per camera frame (the published oracle's 2 × radius 4).
const SUBMAP: usize = 8;

impl Localiser {
    fn oracle(nav: NavigationMap, scene: Arc<mnav_sim::scene::Scene>) -> Self {
        Self::Oracle {
            nav: Box::new(nav),
            scene,
            renderer: Renderer::new(),
            frame: Frame::default(),
            index: 0,
        }
    }

    fn reachable_nodes(&self) -> usize {
        match self {
            Self::Oracle { nav, .. } => nav.costs.reachable_count(),
            Self::Mast3r(m) => m.costs.reachable_count(),
        }
    }
}

impl Mast3rLocaliser {
    /// The submap: every map frame while lost (at most [`SUBMAP`], evenly spread), else the frames
    /// around the last localisation.
    fn submap(&self) -> Vec<usize> {
        let n = self.images.len();
        match self.last {
            None if n <= SUBMAP => (0..n).collect(),
            None => (0..SUBMAP).map(|k| k * (n - 1) / (SUBMAP - 1)).collect(),
            Some(last) => {
                let lo = last.saturating_sub(SUBMAP / 2);
                let hi = (lo + SUBMAP).min(n);
                (hi.saturating_sub(SUBMAP)..hi).collect()
            }
        }
    }

    /// The costmap of a camera frame and its pointmap (model size).
    fn costmap(
        &mut self,
        camera: &CameraFrame,
        compute: &dyn MinPlusBackend,
    ) -> Result<(mnav_core::QueryCostmap, Pointmap)> {
        let image = self.service.prepare(&camera.rgb, camera.width, camera.height)?;
        let geometry = self.service.geometry(&image)?;
        let mut references = Vec::new();
        for c in self.submap() {
            let found = self.service.correspondences(&image, &self.images[c])?;
            references.push(mnav_core::ReferenceMatches {
                frame: c as u32,
                matches: found.matches,
            });
        }
        self.last = references
            .iter()
            .max_by_key(|r| r.matches.len())
            .filter(|r| !r.matches.is_empty())
            .map(|r| r.frame as usize)
            .or(self.last);
        let pointmaps: Vec<&Pointmap> = references
            .iter()
            .map(|r| &self.run.pointmaps[r.frame as usize])
            .collect();
        // Wrong matches onto low-cost pixels would give whole regions of the view costs near
        // zero (Eq. 5 takes the least); the verification drops them.
        let query = mnav_core::Query {
            pointmap: geometry.pointmap.clone(),
            references,
        }
        .verified(&pointmaps, &mnav_core::VerifyOptions::default());
        let result = self
            .map
            .query_costmap_with(&query, &pointmaps, &self.costs, compute)?;
        Ok((result, geometry.pointmap))
    }
}

/// What the loop sees of the robot this frame.
#[derive(Debug)]
pub enum Sight<'a> {
    /// The simulator's ground-truth pose (oracle localisation renders the view there).
    Pose(mnav_sim::render::Pose2),
    /// A camera frame (MASt3R localisation).
    Camera(&'a CameraFrame),
}

/// One frame's work, from what the robot sees to a command: localisation and the WayPixel costmap,
/// then the controller.
pub struct Pipeline {
    localiser: Localiser,
    compute: Arc<dyn MinPlusBackend + Send + Sync>,
    predictor: Option<WaypointPredictor>,
    follower: WaypointFollower,
    steering: BearingSteering,
    recovery: StallRecovery,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field(
                "controller",
                &if self.predictor.is_some() {
                    "pixelreact"
                } else {
                    "analytic"
                },
            )
            .finish()
    }
}

/// What one frame gave.
#[derive(Debug)]
pub struct Step {
    /// Velocity (m/s, rad/s) for a robot stepping at the camera rate.
    pub command: Velocity,
    pub waypoints: Vec<[f32; 4]>,
    pub estimate: Option<f64>,
    pub reference: Option<u32>,
    pub costmap: Option<WayPixelCostmap>,
    pub timings: StageSeconds,
    /// The estimate fell within the goal tolerance (the command is zero).
    pub reached: bool,
}

impl Pipeline {
    /// `controller`: `pixelreact` (the shipped weights) or `analytic`.
    fn new(localiser: Localiser, controller: &str) -> Result<Self> {
        let predictor = match controller {
            "pixelreact" => Some(WaypointPredictor::load(
                crate::shipped::weights("pixelreact", "small")
                    .ok_or_else(|| anyhow!("no shipped weights"))?,
                &PixelReactConfig::small(),
                CostInput::WayPixel,
            )?),
            "analytic" => None,
            other => anyhow::bail!("unknown controller {other:?}"),
        };
        if let Some(p) = &predictor {
            tracing::debug!(
                "pixelreact averages the current and {} earlier views",
                p.context()
            );
        }
        Ok(Self {
            localiser,
            compute: Arc::new(CpuMinPlus),
            predictor,
            follower: WaypointFollower::new(FollowerConfig::default()),
            steering: BearingSteering::default(),
            recovery: StallRecovery::new(RecoveryConfig::default()),
        })
    }

    /// Costmaps computed by `compute` (the CPU by default).
    pub fn with_compute(mut self, compute: Arc<dyn MinPlusBackend + Send + Sync>) -> Self {
        self.compute = compute;
        self
    }

    /// The simulator's pipeline: oracle localisation on `nav`.
    pub fn simulated(
        nav: NavigationMap,
        scene: Arc<mnav_sim::scene::Scene>,
        controller: &str,
    ) -> Result<Self> {
        Self::new(Localiser::oracle(nav, scene), controller)
    }

    /// The command for what the robot sees, for a robot stepping `rate` times a second. `moved` is
    /// the distance odometry saw since the previous frame, when the robot reports odometry: with it
    /// a robot pushing against something it was steered into backs out ([`StallRecovery`]).
    pub fn step(&mut self, sight: Sight, moved: Option<f64>, rate: f64, goal_tolerance: f64) -> Step {
        let mut step = self.step_controller(sight, rate, goal_tolerance);
        if let Some(moved) = moved
            && !step.reached
            && rate > 0.0
        {
            let proposed = (
                (step.command.linear / rate) as f32,
                (step.command.angular / rate) as f32,
            );
            // Never at the goal here: the loop stops there itself (`reached`), so it never searches.
            let (linear, angular) = self.recovery.command(moved as f32, proposed, false);
            // Replaced only when the recovery overrides it (no f32 round trip otherwise).
            if (linear, angular) != proposed {
                step.command = Velocity {
                    linear: f64::from(linear) * rate,
                    angular: f64::from(angular) * rate,
                };
            }
        }
        step
    }

    fn step_controller(&mut self, sight: Sight, rate: f64, goal_tolerance: f64) -> Step {
        let mut timings = StageSeconds::new();
        let mut step = Step {
            // Nothing matched: turn in place to look around.
            command: Velocity {
                linear: 0.0,
                angular: f64::from(SEARCH_TURN) * rate,
            },
            waypoints: Vec::new(),
            estimate: None,
            reference: None,
            costmap: None,
            timings: StageSeconds::new(),
            reached: false,
        };
        let (costed, hfov) = match (&mut self.localiser, sight) {
            (
                Localiser::Oracle {
                    nav,
                    scene,
                    renderer,
                    frame,
                    index,
                },
                Sight::Pose(pose),
            ) => {
                let t = Instant::now();
                let camera = nav.config().camera;
                renderer.render(scene, &camera, &pose, frame);
                timings.insert("view".into(), t.elapsed().as_secs_f64());
                let t = Instant::now();
                *index += 1;
                let view = nav.costmap_with(frame, &pose, *index, self.compute.as_ref());
                timings.insert("localise_and_costmap".into(), t.elapsed().as_secs_f64());
                let costed = view.map_err(anyhow::Error::from).map(|v| {
                    let pointmap = frame.pointmap(&camera);
                    (v.costmap, v.reference_frame, pointmap)
                });
                (costed, camera.hfov_degrees.to_radians())
            }
            (Localiser::Mast3r(m), Sight::Camera(camera)) => {
                let t = Instant::now();
                let costed = m
                    .costmap(camera, self.compute.as_ref())
                    .map(|(q, pointmap)| (q.costmap, q.reference_frame, pointmap));
                timings.insert("localise_and_costmap".into(), t.elapsed().as_secs_f64());
                let hfov = camera.intrinsics.map_or(90f64.to_radians(), |k| {
                    2.0 * (f64::from(k.width) / (2.0 * k.fx)).atan()
                });
                (costed, hfov as f32)
            }
            (_, _) => (
                Err(anyhow!(
                    "the localiser and what the robot sees do not go together"
                )),
                1.0,
            ),
        };
        step.timings = timings;
        let (costmap, reference, pointmap) = match costed {
            Ok(c) => c,
            Err(e) => {
                tracing::debug!("no costmap: {e:#}");
                return step;
            }
        };
        step.estimate = costmap.cost_to_go(&pointmap).map(f64::from);
        step.reference = Some(reference);
        if step.estimate.is_some_and(|c| c <= goal_tolerance) {
            step.command = Velocity::default();
            step.reached = true;
        } else {
            let t = Instant::now();
            let ((linear, angular), waypoints) = self.steer(&costmap, hfov);
            step.timings
                .insert("controller".into(), t.elapsed().as_secs_f64());
            step.command = Velocity {
                linear: f64::from(linear) * rate,
                angular: f64::from(angular) * rate,
            };
            step.waypoints = waypoints;
        }
        step.costmap = Some(costmap);
        step
    }

    /// One step of the controller: `((forward m, turn rad) per step, waypoints)`.
    fn steer(&mut self, costmap: &WayPixelCostmap, hfov: f32) -> ((f32, f32), Vec<[f32; 4]>) {
        match &mut self.predictor {
            Some(predictor) => match predictor.predict_waypixel(costmap) {
                Ok(waypoints) => (self.follower.command(&waypoints), waypoints),
                Err(e) => {
                    tracing::warn!("controller: {e:#}");
                    ((0.0, 0.0), Vec::new())
                }
            },
            None => match lowest_cost_bearing(&waypixel_goalness(costmap), hfov) {
                Some(bearing) => (self.steering.command(bearing, true), Vec::new()),
                None => ((0.0, SEARCH_TURN), Vec::new()),
            },
        }
    }
}

struct Worker {
    pipeline: Pipeline,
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
        let mut last_odometry: Option<[f64; 3]> = None;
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
                (Some(now), Some(before)) => Some((now[0] - before[0]).hypot(now[1] - before[1])),
                _ => None,
            };
            last_odometry = odometry;
            let sight = match &robot.sim {
                Some(sim) => {
                    let Some(pose) = odometry else {
                        continue;
                    };
                    Sight::Pose(sim.world_pose(pose))
                }
                None => Sight::Camera(&frame),
            };
            let step = self.pipeline.step(sight, moved, rate, settings.goal_tolerance);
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
            status.waypoints = step.waypoints;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_robot_that_does_not_move_when_told_to_is_backed_out() {
        use mnav_sim::episode::{Task, setup_episode};
        use mnav_sim::teach::TeachConfig;

        let scene = Arc::new(mnav_sim::house::procedural_house(
            3,
            mnav_sim::house::HouseSize::Medium,
        ));
        let config = TeachConfig::default();
        let geodesics = mnav_sim::route::route_planner(&scene, &config.robot);
        let setup = setup_episode(&scene, &geodesics, &config, Task::Imitate, 0).unwrap();
        let nav = NavigationMap::build(&scene, &setup, &config).unwrap();
        let mut pipeline = Pipeline::simulated(nav, scene.clone(), "analytic").unwrap();
        let pose = setup.start;
        let rate = 10.0;
        // Moving as told: the controller's commands pass; the start of an episode steers forward.
        let first = pipeline.step(Sight::Pose(pose), None, rate, 0.0);
        assert!(first.command.linear / rate >= 0.02, "{:?}", first.command);
        let mut passed = pipeline.step(Sight::Pose(pose), Some(0.05), rate, 0.0);
        assert!(passed.command.linear > 0.0, "{:?}", passed.command);
        // Odometry reports no motion while the controller keeps driving ahead: after a few frames
        // the command backs the robot up.
        let mut backed_up = false;
        for _ in 0..6 {
            passed = pipeline.step(Sight::Pose(pose), Some(0.0), rate, 0.0);
            backed_up |= passed.command.linear < 0.0;
        }
        assert!(backed_up, "never backed up: {:?}", passed.command);
    }
}
