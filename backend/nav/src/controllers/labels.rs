//! The labels as a controller: the ground-truth waypoints a learnt controller is trained on.

use mnav_control::{FollowerConfig, WaypointFollower};
use mnav_protocol::api::Velocity;
use mnav_sim::episode::{Controller, Observation};
use mnav_sim::geodesic::{DistanceField, GeodesicMap};
use mnav_sim::navigation::waypoint_labels;

use super::SearchTurn;

/// The labels themselves: the ground-truth waypoints a learnt controller is trained on (the geodesic
/// shortest path from the true pose) through the same follower. Privileged, not a method a robot
/// can run: the ceiling of what imitating the labels can reach.
pub struct LabelController<'a> {
    field: Option<DistanceField<'a>>,
    follower: WaypointFollower,
    search: SearchTurn,
}

impl<'a> LabelController<'a> {
    pub fn new(geodesics: &'a GeodesicMap, goal: [f32; 2]) -> Self {
        Self {
            field: geodesics.distance_field(goal),
            follower: WaypointFollower::new(FollowerConfig::default()),
            search: SearchTurn::default(),
        }
    }
}

impl Controller for LabelController<'_> {
    fn name(&self) -> &str {
        "labels"
    }

    fn act(&mut self, observation: &Observation) -> Velocity {
        let labels = self
            .field
            .as_ref()
            .and_then(|f| waypoint_labels(f, &observation.pose));
        let (linear, angular) = match labels {
            Some((waypoints, _)) => self.search.follow(self.follower.command(&waypoints[..])),
            None => self.search.step(),
        };
        observation.per_step(linear, angular)
    }
}

impl std::fmt::Debug for LabelController<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LabelController").finish_non_exhaustive()
    }
}
