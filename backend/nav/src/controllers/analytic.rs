//! The analytic baseline in a simulated episode (no learning).

use mnav_protocol::api::Velocity;
use mnav_sim::episode::{Controller, Observation};
use mnav_sim::navigation::NavigationMap;
use mnav_sim::scene::Scene;

use super::steering::BearingSteering;
use super::{EpisodeView, SearchTurn, ViewMatching};

/// The analytic baseline (no learning): turn toward the image columns where the costmap is lowest
/// (the top decile of goal-ness), slow down while the turn is large.
pub struct AnalyticController<'a> {
    view: EpisodeView<'a>,
    steering: BearingSteering,
    search: SearchTurn,
    estimate: Option<f32>,
}

impl<'a> AnalyticController<'a> {
    pub fn new(scene: &'a Scene, nav: &'a NavigationMap, matching: ViewMatching<'a>) -> Self {
        Self {
            view: EpisodeView::new(scene, nav, matching),
            steering: BearingSteering::default(),
            search: SearchTurn::default(),
            estimate: None,
        }
    }
}

impl Controller for AnalyticController<'_> {
    fn name(&self) -> &str {
        "analytic"
    }

    fn cost_to_go(&self) -> Option<f32> {
        self.estimate
    }

    fn act(&mut self, observation: &Observation) -> Velocity {
        let view = self
            .view
            .observe(&observation.pose, observation.step as u64 + 2_000_000);
        let hfov = self.view.nav.config().camera.hfov_degrees.to_radians();
        let view = view.ok();
        self.estimate = view.as_ref().and_then(|v| v.costmap.cost_to_go(&v.pointmap));
        let (linear, angular) = match view.and_then(|v| self.steering.toward_lowest_costs(&v.costmap, hfov)) {
            Some(command) => self.search.follow(command),
            None => self.search.step(),
        };
        observation.per_step(linear, angular)
    }
}

impl std::fmt::Debug for AnalyticController<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AnalyticController")
            .field("estimate", &self.estimate)
            .finish_non_exhaustive()
    }
}
