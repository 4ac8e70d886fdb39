//! Controllers that drive the simulated robot from what its camera sees: the learnt PixelReact /
//! ObjectReact networks and the analytic costmap-steering baseline. Each renders the current view,
//! costs it against the episode's map ([`NavigationMap`]) and turns the result into a command.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use mnav_control::dataset::{NO_OBJECT, PLANE};
use mnav_control::encoding::INPUT_HW;
use mnav_control::{
    CostInput, EmbeddingContext, FollowerConfig, PixelReactConfig, PixelReactNet, RecoveryConfig, Sample,
    StallRecovery, WaypointFollower, load_network, wayobject_goalness, waypixel_goalness, weights_context,
};
use mnav_core::WayPixelCostmap;
use mnav_sim::episode::{Controller, Observation, SUCCESS_DISTANCE};
use mnav_sim::geodesic::{DistanceField, GeodesicMap};
use mnav_sim::navigation::{NavigationMap, object_costs, waypoint_labels};
use mnav_sim::render::{Frame, Renderer};
use mnav_sim::scene::Scene;

/// Turn applied (radians per step) while the view cannot be costed (nothing matched), to look around.
pub const SEARCH_TURN: f32 = 0.1;

/// The learnt part of a controller: the view's costmap (and, for WayObject, its object instances)
/// encoded and run through the network to a waypoint rollout.
pub struct WaypointPredictor {
    net: PixelReactNet,
    input: CostInput,
    context: EmbeddingContext,
}

impl WaypointPredictor {
    /// Loads the weights (from `train fit` or `train context`) for `config`; the network reads
    /// `input` costmaps and averages as many earlier views as the weights were trained for.
    pub fn load(weights: &[u8], config: &PixelReactConfig, input: CostInput) -> Result<Self> {
        let net = load_network(config, weights, &Device::Cpu).context("loading the controller weights")?;
        let previous = weights_context(weights).context("reading the controller weights' metadata")?;
        Ok(Self {
            net,
            input,
            context: EmbeddingContext::new(previous),
        })
    }

    /// Averages the embeddings of the current and `previous` earlier costmaps (the published
    /// `goal_uses_context`; 0 reads the current costmap alone), whatever the weights say.
    pub fn with_context(mut self, previous: usize) -> Self {
        self.context = EmbeddingContext::new(previous);
        self
    }

    /// The earlier views averaged with the current one.
    pub fn context(&self) -> usize {
        self.context.previous()
    }

    /// The rollout `[x forward, y left, cos, sin]` (0.2 m units) for a costed `frame`.
    pub fn predict(&mut self, frame: &Frame, costmap: &WayPixelCostmap) -> Result<Vec<[f32; 4]>> {
        let sample = match self.input {
            CostInput::WayObject => view_sample(frame, costmap),
            CostInput::WayPixel => waypixel_sample(costmap),
        };
        self.predict_sample(&sample)
    }

    /// [`Self::predict`] for a WayPixel network, which needs no object instances (real cameras).
    pub fn predict_waypixel(&mut self, costmap: &WayPixelCostmap) -> Result<Vec<[f32; 4]>> {
        anyhow::ensure!(
            self.input == CostInput::WayPixel,
            "a WayObject network needs the view's object instances"
        );
        self.predict_sample(&waypixel_sample(costmap))
    }

    /// The rollout for a view's goal-ness planes (a [`Sample`]'s labels are not read).
    pub fn predict_sample(&mut self, sample: &Sample) -> Result<Vec<[f32; 4]>> {
        let (oh, ow) = INPUT_HW;
        let x = Tensor::from_vec(sample.encode(self.input).data, (1, oh, ow, 8), &Device::Cpu)?;
        let embedding = self.net.embed_t(&x, false)?;
        let out = self.net.heads(&self.context.push_and_mean(embedding)?)?;
        Ok(out
            .waypoints
            .squeeze(0)?
            .to_vec2::<f32>()?
            .into_iter()
            .map(|w| [w[0], w[1], w[2], w[3]])
            .collect())
    }
}

/// A costed view as an unlabelled sample: both goal-ness planes (WayPixel, and WayObject from the
/// view's object instances); training sets the labels.
pub fn view_sample(frame: &Frame, costmap: &WayPixelCostmap) -> Sample {
    let (h, w) = (frame.height as usize, frame.width as usize);
    Sample {
        wayobject: wayobject_goalness(&frame.instance, (h, w), &object_costs(frame, costmap), NO_OBJECT),
        ..waypixel_sample(costmap)
    }
}

/// The WayPixel plane alone, unlabelled (a real camera has no object instances).
fn waypixel_sample(costmap: &WayPixelCostmap) -> Sample {
    Sample {
        waypixel: waypixel_goalness(costmap),
        wayobject: vec![NO_OBJECT; PLANE],
        waypoints: [[0.0; 4]; mnav_control::WAYPOINTS],
        distance: 0.0,
    }
}

/// Every costed view a [`LearntController`] drove on, in order, with the pose it was seen from:
/// shared with whoever reads it after the episode (`train data --drives`).
pub type DriveRecord = std::rc::Rc<std::cell::RefCell<Vec<(mnav_sim::render::Pose2, Sample)>>>;

/// The learnt controller: costmap → encoding → network → waypoints → follower.
pub struct LearntController<'a> {
    name: String,
    scene: &'a Scene,
    nav: &'a NavigationMap,
    predictor: WaypointPredictor,
    follower: WaypointFollower,
    renderer: Renderer,
    frame: Frame,
    /// The last rollout predicted (for display and tests).
    pub last_waypoints: Vec<[f32; 4]>,
    /// The last view's [`WayPixelCostmap::cost_to_go`].
    estimate: Option<f32>,
    record: Option<DriveRecord>,
}

impl<'a> LearntController<'a> {
    /// Loads the weights (from `train fit`) for `config` and reads `input` costmaps.
    pub fn new(
        name: &str,
        scene: &'a Scene,
        nav: &'a NavigationMap,
        weights: &[u8],
        config: &PixelReactConfig,
        input: CostInput,
    ) -> Result<Self> {
        Ok(Self {
            name: name.to_string(),
            scene,
            nav,
            predictor: WaypointPredictor::load(weights, config, input)?,
            follower: WaypointFollower::new(FollowerConfig::default()),
            renderer: Renderer::new(),
            frame: Frame::default(),
            last_waypoints: Vec::new(),
            estimate: None,
            record: None,
        })
    }

    /// Keeps every costed view (both planes, labels zero) and its pose in `record`.
    pub fn recording(mut self, record: DriveRecord) -> Self {
        self.record = Some(record);
        self
    }

    /// Averages the network's embeddings over the current and `previous` earlier views
    /// ([`WaypointPredictor::with_context`]).
    pub fn with_context(mut self, previous: usize) -> Self {
        self.predictor = self.predictor.with_context(previous);
        self
    }

    /// [`Self::with_context`] when `previous` is given; otherwise what the weights were trained for.
    pub fn with_context_override(self, previous: Option<usize>) -> Self {
        match previous {
            Some(p) => self.with_context(p),
            None => self,
        }
    }

    fn rollout(&mut self, observation: &Observation) -> Result<Vec<[f32; 4]>> {
        let view = self.nav.observe(
            self.scene,
            &mut self.renderer,
            &mut self.frame,
            &observation.pose,
            observation.step as u64 + 1_000_000,
        );
        // A view without a costmap leaves no estimate.
        self.estimate = view.as_ref().ok().and_then(|v| v.costmap.cost_to_go(&v.pointmap));
        let view = view?;
        match &self.record {
            Some(record) => {
                let sample = view_sample(&self.frame, &view.costmap);
                let waypoints = self.predictor.predict_sample(&sample)?;
                record.borrow_mut().push((observation.pose, sample));
                Ok(waypoints)
            }
            None => self.predictor.predict(&self.frame, &view.costmap),
        }
    }
}

impl Controller for LearntController<'_> {
    fn name(&self) -> &str {
        &self.name
    }

    fn cost_to_go(&self) -> Option<f32> {
        self.estimate
    }

    fn act(&mut self, observation: &Observation) -> (f32, f32) {
        match self.rollout(observation) {
            Ok(waypoints) => {
                let command = self.follower.command(&waypoints);
                self.last_waypoints = waypoints;
                command
            }
            Err(e) => {
                tracing::debug!(
                    "step {}: no costmap ({e:#}); turning to look around",
                    observation.step
                );
                (0.0, SEARCH_TURN)
            }
        }
    }
}

/// Any controller with [`StallRecovery`] on top: odometry (the pose change since the last step)
/// tells when the robot is pushing against something, and the recovery backs it out. The inner
/// controller still sees every step, so its own state stays current. Where the inner controller's
/// [`Controller::cost_to_go`] is within the success distance (where the server's navigation loop
/// would stop) but the episode goes on, a stall or dithering starts a search along the goal.
pub struct Recovering<'a> {
    inner: Box<dyn Controller + 'a>,
    recovery: StallRecovery,
    last_pose: Option<mnav_sim::render::Pose2>,
}

impl<'a> Recovering<'a> {
    pub fn new(inner: Box<dyn Controller + 'a>, config: RecoveryConfig) -> Self {
        Self {
            inner,
            recovery: StallRecovery::new(config),
            last_pose: None,
        }
    }
}

impl Controller for Recovering<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn cost_to_go(&self) -> Option<f32> {
        self.inner.cost_to_go()
    }

    fn act(&mut self, observation: &Observation) -> (f32, f32) {
        let pose = observation.pose;
        let moved = self.last_pose.map_or(0.0, |p| (pose.x - p.x).hypot(pose.z - p.z));
        self.last_pose = Some(pose);
        let proposed = self.inner.act(observation);
        let at_goal = self.inner.cost_to_go().is_some_and(|c| c <= SUCCESS_DISTANCE);
        let command = self.recovery.command(moved, proposed, at_goal);
        if command != proposed {
            tracing::debug!(
                "step {}: stalled; recovering (cost to go {:?}, {} searches at the goal)",
                observation.step,
                self.inner.cost_to_go(),
                self.recovery.searches()
            );
        }
        command
    }
}

/// Wraps `controller` in [`Recovering`] unless `off`.
pub fn with_recovery<'a>(controller: Box<dyn Controller + 'a>, off: bool) -> Box<dyn Controller + 'a> {
    if off {
        controller
    } else {
        Box::new(Recovering::new(controller, RecoveryConfig::default()))
    }
}

/// The labels themselves: the ground-truth waypoints a learnt controller is trained on (the geodesic
/// shortest path from the true pose) through the same follower. Privileged, not a method a robot
/// can run: the ceiling of what imitating the labels can reach.
pub struct LabelController<'a> {
    field: Option<DistanceField<'a>>,
    follower: WaypointFollower,
}

impl<'a> LabelController<'a> {
    pub fn new(geodesics: &'a GeodesicMap, goal: [f32; 2]) -> Self {
        Self {
            field: geodesics.distance_field(goal),
            follower: WaypointFollower::new(FollowerConfig::default()),
        }
    }
}

impl Controller for LabelController<'_> {
    fn name(&self) -> &str {
        "labels"
    }

    fn act(&mut self, observation: &Observation) -> (f32, f32) {
        let labels = self
            .field
            .as_ref()
            .and_then(|f| waypoint_labels(f, &observation.pose));
        match labels {
            Some((waypoints, _)) => self.follower.command(&waypoints[..]),
            None => (0.0, SEARCH_TURN),
        }
    }
}

/// Turn toward a bearing (radians, positive left) within the follower's per-step limits, moving
/// forward less the larger the turn (nothing beyond 0.6 rad): the baselines' shared steering.
#[derive(Debug, Clone, Copy)]
pub struct BearingSteering {
    max_linear: f32,
    max_angular: f32,
}

impl Default for BearingSteering {
    fn default() -> Self {
        let follower = FollowerConfig::default();
        Self {
            max_linear: follower.max_linear,
            max_angular: follower.max_angular,
        }
    }
}

impl BearingSteering {
    /// The command toward `bearing`; `forward` false turns in place.
    pub fn command(&self, bearing: f32, forward: bool) -> (f32, f32) {
        let angular = bearing.clamp(-self.max_angular, self.max_angular);
        let linear = if forward {
            self.max_linear * (1.0 - (bearing.abs() / 0.6).min(1.0))
        } else {
            0.0
        };
        (linear, angular)
    }
}

/// The analytic baseline (no learning): turn toward the image columns where the costmap is lowest
/// (the top decile of goal-ness), slow down while the turn is large.
pub struct AnalyticController<'a> {
    scene: &'a Scene,
    nav: &'a NavigationMap,
    renderer: Renderer,
    frame: Frame,
    steering: BearingSteering,
    estimate: Option<f32>,
}

impl<'a> AnalyticController<'a> {
    pub fn new(scene: &'a Scene, nav: &'a NavigationMap) -> Self {
        Self {
            scene,
            nav,
            renderer: Renderer::new(),
            frame: Frame::default(),
            steering: BearingSteering::default(),
            estimate: None,
        }
    }
}

/// Bearing (radians, positive left) of the goal-ness-weighted centre of the best decile of columns'
/// pixels in a 60×80 plane for a camera of horizontal field of view `hfov`; `None` when nothing is
/// reachable.
pub fn lowest_cost_bearing(goalness: &[u8], hfov: f32) -> Option<f32> {
    let (_, w) = INPUT_HW;
    let best = goalness.iter().copied().max().filter(|&g| g > 0)?;
    let threshold = best.saturating_sub(10).max(1);
    let (mut sum, mut weight) = (0f32, 0f32);
    for (i, &g) in goalness.iter().enumerate() {
        if g >= threshold {
            let x = (i % w) as f32 + 0.5;
            let weight_here = f32::from(g);
            sum += x * weight_here;
            weight += weight_here;
        }
    }
    let cx = sum / weight;
    // Pinhole: offset from the centre over the focal length (in plane pixels).
    let focal = (w as f32 / 2.0) / (hfov / 2.0).tan();
    Some(-((cx - w as f32 / 2.0) / focal).atan())
}

impl Controller for AnalyticController<'_> {
    fn name(&self) -> &str {
        "analytic"
    }

    fn cost_to_go(&self) -> Option<f32> {
        self.estimate
    }

    fn act(&mut self, observation: &Observation) -> (f32, f32) {
        let view = self.nav.observe(
            self.scene,
            &mut self.renderer,
            &mut self.frame,
            &observation.pose,
            observation.step as u64 + 2_000_000,
        );
        let hfov = self.nav.config().camera.hfov_degrees.to_radians();
        let view = view.ok();
        self.estimate = view.as_ref().and_then(|v| v.costmap.cost_to_go(&v.pointmap));
        match view.and_then(|v| lowest_cost_bearing(&waypixel_goalness(&v.costmap), hfov)) {
            Some(bearing) => self.steering.command(bearing, true),
            None => (0.0, SEARCH_TURN),
        }
    }
}

/// The image-relative baseline (GNM-style, not learnt): localise to the nearest map image (the
/// published oracle), take the next image toward the goal along the teach sequence as the subgoal,
/// estimate where the subgoal camera is from the matched 3D points of the two views (a 2-D rigid fit
/// on the floor plane) and drive toward it.
pub struct ImageRelativeController<'a> {
    scene: &'a Scene,
    nav: &'a NavigationMap,
    renderer: Renderer,
    frame: Frame,
    steering: BearingSteering,
    /// The map image localised to at the previous step: localisation searches a temporal window
    /// after it (as GNM deployments do), so a route that passes a place twice does not send the
    /// robot back.
    localised: Option<usize>,
}

/// Map images a localisation may move ahead (toward the goal) of the previous one, or back.
const WINDOW_AHEAD: usize = 4;
const WINDOW_BACK: usize = 1;

impl<'a> ImageRelativeController<'a> {
    pub fn new(scene: &'a Scene, nav: &'a NavigationMap) -> Self {
        Self {
            scene,
            nav,
            renderer: Renderer::new(),
            frame: Frame::default(),
            steering: BearingSteering::default(),
            localised: None,
        }
    }

    /// The subgoal camera's floor position `(x right, z forward)` in the current camera frame.
    fn subgoal_offset(&mut self, observation: &Observation) -> Option<[f32; 2]> {
        let config = self.nav.config();
        let camera = config.camera;
        self.renderer
            .render(self.scene, &camera, &observation.pose, &mut self.frame);
        let goal_frame = self.nav.goal.frame as usize;
        let frames = self.nav.recording.frames.len();
        let candidates = self.nav.candidates(&observation.pose);
        let within = |c: usize, last: usize| {
            // Steps toward the goal count as "ahead" whichever way the teach sequence runs.
            let (ahead, back) = if goal_frame >= last {
                (c >= last, last - c.min(last))
            } else {
                (c <= last, c.saturating_sub(last))
            };
            let gap = c.abs_diff(last);
            if ahead {
                gap <= WINDOW_AHEAD
            } else {
                back <= WINDOW_BACK
            }
        };
        let nearest = match self.localised {
            Some(last) => candidates
                .iter()
                .map(|&c| c as usize)
                .find(|&c| within(c, last))
                .unwrap_or(last),
            None => *candidates.first()? as usize,
        };
        self.localised = Some(nearest);
        let subgoal = match nearest.cmp(&goal_frame) {
            std::cmp::Ordering::Less => nearest + 1,
            std::cmp::Ordering::Greater => nearest - 1,
            std::cmp::Ordering::Equal => nearest,
        }
        .min(frames - 1);
        let query = mnav_sim::oracle::View {
            frame: &self.frame,
            pose: observation.pose,
            camera,
        };
        let map_view = mnav_sim::oracle::View {
            frame: &self.nav.recording.frames[subgoal],
            pose: self.nav.recording.poses[subgoal],
            camera,
        };
        let exact = mnav_sim::oracle::oracle_matches(&query, &map_view, config.match_stride);
        let index = observation.step as u64 + 3_000_000;
        let matches = config.noise.matches(exact, camera.width, camera.height, index);
        let (query_points, _) = config.noise.pointmap(&self.frame, &camera, index);
        let map_points = &self.nav.recording.run.pointmaps[subgoal];
        let pairs: Vec<([f32; 2], [f32; 2])> = matches
            .iter()
            .filter_map(|(q, m)| {
                let q = query_points.get(*q)?;
                let m = map_points.get(*m)?;
                Some(([m[0], m[2]], [q[0], q[2]]))
            })
            .collect();
        rigid_fit_2d(&pairs).map(|(_, t)| t)
    }
}

/// Least-squares rotation angle and translation with `to ≈ R(θ)·from + t` (2-D Kabsch); `None`
/// with fewer than three pairs.
pub fn rigid_fit_2d(pairs: &[([f32; 2], [f32; 2])]) -> Option<(f32, [f32; 2])> {
    if pairs.len() < 3 {
        return None;
    }
    let n = pairs.len() as f32;
    type Pick = fn(&([f32; 2], [f32; 2])) -> [f32; 2];
    let mean = |pick: Pick| {
        let s = pairs
            .iter()
            .map(pick)
            .fold([0f32; 2], |a, p| [a[0] + p[0], a[1] + p[1]]);
        [s[0] / n, s[1] / n]
    };
    let (mf, mt) = (mean(|p| p.0), mean(|p| p.1));
    let (mut sxx, mut sxy, mut syx, mut syy) = (0f32, 0f32, 0f32, 0f32);
    for (f, t) in pairs {
        let (a, b) = ([f[0] - mf[0], f[1] - mf[1]], [t[0] - mt[0], t[1] - mt[1]]);
        sxx += a[0] * b[0];
        sxy += a[0] * b[1];
        syx += a[1] * b[0];
        syy += a[1] * b[1];
    }
    let theta = (sxy - syx).atan2(sxx + syy);
    let (c, s) = (theta.cos(), theta.sin());
    let t = [mt[0] - (c * mf[0] - s * mf[1]), mt[1] - (s * mf[0] + c * mf[1])];
    Some((theta, t))
}

impl Controller for ImageRelativeController<'_> {
    fn name(&self) -> &str {
        "image-relative"
    }

    fn act(&mut self, observation: &Observation) -> (f32, f32) {
        match self.subgoal_offset(observation) {
            Some([x, z]) => {
                // Camera x is right: a subgoal to the left has negative x; positive angular turns left.
                self.steering.command((-x).atan2(z), z > 0.0)
            }
            None => (0.0, SEARCH_TURN),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_fit_recovers_a_motion() {
        let (theta, t) = (0.4f32, [1.5f32, -0.7f32]);
        let (c, s) = (theta.cos(), theta.sin());
        let pairs: Vec<([f32; 2], [f32; 2])> = [[0.0, 1.0], [2.0, 3.0], [-1.0, 4.0], [0.5, 0.2]]
            .iter()
            .map(|p| (*p, [c * p[0] - s * p[1] + t[0], s * p[0] + c * p[1] + t[1]]))
            .collect();
        let (got_theta, got_t) = rigid_fit_2d(&pairs).unwrap();
        assert!((got_theta - theta).abs() < 1e-5);
        assert!((got_t[0] - t[0]).abs() < 1e-4 && (got_t[1] - t[1]).abs() < 1e-4);
        assert!(rigid_fit_2d(&pairs[..2]).is_none());
    }

    #[test]
    fn recovery_backs_a_robot_out_of_the_corner_it_drove_into() {
        use mnav_sim::episode::{Task, setup_episode};
        use mnav_sim::house::{HouseSize, procedural_house};
        use mnav_sim::teach::TeachConfig;

        /// Full speed ahead, whatever it sees; `arrived` says it believes it is at the goal.
        struct Forward {
            arrived: bool,
        }
        impl Controller for Forward {
            fn name(&self) -> &str {
                "forward"
            }
            fn act(&mut self, _: &Observation) -> (f32, f32) {
                (0.05, 0.0)
            }
            fn cost_to_go(&self) -> Option<f32> {
                Some(if self.arrived { 0.2 } else { 3.0 })
            }
        }

        let scene = procedural_house(3, HouseSize::Medium);
        let config = TeachConfig::default();
        let robot = config.robot;
        let geodesics = mnav_sim::route::robot_geodesics(&scene, &robot);
        let setup = setup_episode(&scene, &geodesics, &config, Task::Imitate, 0).unwrap();
        let drive = |controller: &mut dyn Controller| {
            let mut pose = setup.start;
            let mut moves = Vec::new();
            let mut backed_up = false;
            for step in 0..600 {
                let (v, w) = controller.act(&Observation {
                    pose,
                    step,
                    setup: &setup,
                });
                backed_up |= v < 0.0;
                moves.push(robot.step(&scene, &mut pose, v, w).moved);
            }
            (moves, backed_up)
        };
        // Alone, the controller ends pressed into something for good.
        let (moves, backed_up) = drive(&mut Forward { arrived: false });
        assert!(!backed_up);
        assert!(
            moves[500..].iter().all(|&m| m < 1e-3),
            "the straight drive should end stuck"
        );
        // With the recovery it backs out, and keeps moving.
        let mut recovering = Recovering::new(Box::new(Forward { arrived: false }), RecoveryConfig::default());
        let (moves, backed_up) = drive(&mut recovering);
        assert!(backed_up);
        assert!(recovering.recovery.recoveries() >= 1);
        assert_eq!(recovering.recovery.searches(), 0, "not at the goal: no search");
        let late: f32 = moves[500..].iter().sum();
        assert!(late > 0.5, "moved {late} m in the last 100 steps");
        // Believing it has arrived (the oracle has not stopped it), each stall is a search instead.
        let mut searching = Recovering::new(Box::new(Forward { arrived: true }), RecoveryConfig::default());
        let (moves, _) = drive(&mut searching);
        assert!(searching.recovery.searches() >= 1);
        assert_eq!(searching.recovery.searches(), searching.recovery.recoveries());
        assert_eq!(
            searching.cost_to_go(),
            Some(0.2),
            "the wrapper passes the estimate on"
        );
        let late: f32 = moves[500..].iter().sum();
        assert!(late > 0.5, "moved {late} m in the last 100 steps");
    }

    #[test]
    fn bearing_points_at_the_best_columns() {
        let (h, w) = INPUT_HW;
        let mut plane = vec![0u8; h * w];
        // Best goal-ness in the left fifth.
        for y in 0..h {
            for x in 0..16 {
                plane[y * w + x] = 95;
            }
            for x in 16..w {
                plane[y * w + x] = 20;
            }
        }
        let b = lowest_cost_bearing(&plane, 120f32.to_radians()).unwrap();
        assert!(b > 0.5, "left is positive: {b}");
        plane.iter_mut().for_each(|g| *g = 0);
        assert_eq!(lowest_cost_bearing(&plane, 1.0), None);
    }
}
