//! The learnt controller in a simulated episode: the view rendered at the pose, costed on the
//! episode's map (oracle localisation), encoded and run through the network, the waypoints
//! followed.

use mnav_control::{CostInput, FollowerConfig, PixelReactConfig, Sample, WaypointFollower};
use mnav_core::Waypoint;
use mnav_protocol::api::Velocity;
use mnav_sim::episode::{Controller, Observation};
use mnav_sim::navigation::NavigationMap;
use mnav_sim::scene::Scene;

use super::{EpisodeView, SearchTurn, ViewMatching};
use crate::NavError;
use crate::predictor::{WaypointPredictor, view_sample};

/// Every costed view a [`LearntController`] drove on, in order, with the pose it was seen from:
/// shared with whoever reads it after the episode (`train data --drives`).
pub type DriveRecord = std::rc::Rc<std::cell::RefCell<Vec<(mnav_sim::render::Pose2, Sample)>>>;

/// The learnt controller: costmap → encoding → network → waypoints → follower.
pub struct LearntController<'a> {
    name: String,
    view: EpisodeView<'a>,
    predictor: WaypointPredictor,
    follower: WaypointFollower,
    search: SearchTurn,
    /// The last rollout predicted (for display and tests).
    pub last_waypoints: Vec<Waypoint>,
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
        matching: ViewMatching<'a>,
        weights: &[u8],
        config: &PixelReactConfig,
        input: CostInput,
    ) -> Result<Self, NavError> {
        Ok(Self {
            name: name.to_string(),
            view: EpisodeView::new(scene, nav, matching),
            predictor: WaypointPredictor::load(weights, config, input)?,
            follower: WaypointFollower::new(FollowerConfig::default()),
            search: SearchTurn::default(),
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

    fn rollout(&mut self, observation: &Observation) -> Result<Vec<Waypoint>, NavError> {
        let view = self
            .view
            .observe(&observation.pose, observation.step as u64 + 1_000_000);
        // A view without a costmap leaves no estimate.
        self.estimate = view.as_ref().ok().and_then(|v| v.costmap.cost_to_go(&v.pointmap));
        let view = view?;
        match &self.record {
            Some(record) => {
                let sample = view_sample(&self.view.frame, &view.costmap);
                let waypoints = self.predictor.predict_sample(&sample)?;
                record.borrow_mut().push((observation.pose, sample));
                Ok(waypoints)
            }
            None => self.predictor.predict(&self.view.frame, &view.costmap),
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

    fn act(&mut self, observation: &Observation) -> Velocity {
        match self.rollout(observation) {
            Ok(waypoints) => {
                let (linear, angular) = self.search.follow(self.follower.command(&waypoints));
                self.last_waypoints = waypoints;
                observation.per_step(linear, angular)
            }
            Err(e) => {
                tracing::debug!(
                    "step {}: no costmap ({e:#}); turning to look around",
                    observation.step
                );
                let (linear, angular) = self.search.step();
                observation.per_step(linear, angular)
            }
        }
    }
}

impl std::fmt::Debug for LearntController<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LearntController")
            .field("name", &self.name)
            .field("estimate", &self.estimate)
            .finish_non_exhaustive()
    }
}
