//! One camera frame's work, from what the robot sees to a velocity command: localisation and the
//! WayPixel costmap ([`Localiser`]), the costmap policy (PixelReact's waypoints and their
//! follower, or the analytic steering), and the stall recovery when odometry shows the robot
//! stuck. The server's navigation loop and `bench nav` run it.

use std::time::Instant;

use mnav_control::{FollowerConfig, RecoveryConfig, StallRecovery, WaypointFollower};
use mnav_core::{CpuMinPlus, MinPlusBackend, WayPixelCostmap, Waypoint};
use mnav_protocol::StageSeconds;
use mnav_protocol::api::Velocity;

use crate::NavError;
use crate::controllers::{BearingSteering, SearchTurn};
use crate::localiser::{Localiser, Sight};
use crate::method::Method;
use crate::predictor::WaypointPredictor;

/// What turns a costmap into a command in the pipeline (made by [`Method::costmap_policy`]).
#[derive(Debug)]
pub enum CostmapPolicy {
    /// A learnt network's waypoints through the follower.
    Learnt {
        predictor: Box<WaypointPredictor>,
        follower: WaypointFollower,
    },
    /// Toward the columns of lowest cost.
    Analytic { steering: BearingSteering },
}

impl CostmapPolicy {
    pub fn learnt(predictor: WaypointPredictor) -> Self {
        Self::Learnt {
            predictor: Box::new(predictor),
            follower: WaypointFollower::new(FollowerConfig::default()),
        }
    }

    pub fn analytic() -> Self {
        Self::Analytic {
            steering: BearingSteering::default(),
        }
    }

    pub fn method(&self) -> Method {
        match self {
            Self::Learnt { .. } => Method::PixelReact,
            Self::Analytic { .. } => Method::Analytic,
        }
    }

    /// One step: `((forward m, turn rad) per step, waypoints)`; `None` when the analytic steering
    /// finds nothing reachable.
    fn steer(&mut self, costmap: &WayPixelCostmap, hfov: f32) -> Option<((f32, f32), Vec<Waypoint>)> {
        match self {
            Self::Learnt { predictor, follower } => match predictor.predict_waypixel(costmap) {
                Ok(waypoints) => Some((follower.command(&waypoints), waypoints)),
                Err(e) => {
                    tracing::warn!("controller: {e}");
                    Some(((0.0, 0.0), Vec::new()))
                }
            },
            Self::Analytic { steering } => steering
                .toward_lowest_costs(costmap, hfov)
                .map(|command| (command, Vec::new())),
        }
    }
}

/// The navigation agent for one map and goal: localiser, policy, recovery.
pub struct Pipeline {
    localiser: Box<dyn Localiser>,
    compute: std::sync::Arc<dyn MinPlusBackend + Send + Sync>,
    policy: CostmapPolicy,
    recovery: StallRecovery,
    search: SearchTurn,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("method", &self.policy.method())
            .finish()
    }
}

/// What one frame gave.
#[derive(Debug)]
pub struct Step {
    pub command: Velocity,
    pub waypoints: Vec<Waypoint>,
    /// Metres left to the goal, as the costmap estimates it.
    pub estimate: Option<f64>,
    pub reference: Option<u32>,
    pub costmap: Option<WayPixelCostmap>,
    pub timings: StageSeconds,
    /// The estimate fell within the goal tolerance (the command is zero).
    pub reached: bool,
}

impl Pipeline {
    /// `method`: [`Method::PixelReact`] (the shipped weights for the localiser's costmaps) or
    /// [`Method::Analytic`].
    pub fn new(localiser: Box<dyn Localiser>, method: Method) -> Result<Self, NavError> {
        let policy = method.costmap_policy(localiser.costmap_source())?;
        Ok(Self {
            localiser,
            compute: std::sync::Arc::new(CpuMinPlus),
            policy,
            recovery: StallRecovery::new(RecoveryConfig::default()),
            search: SearchTurn::default(),
        })
    }

    /// Costmaps computed by `compute` (the CPU by default).
    pub fn with_compute(mut self, compute: std::sync::Arc<dyn MinPlusBackend + Send + Sync>) -> Self {
        self.compute = compute;
        self
    }

    /// Map nodes with a finite cost to the goal.
    pub fn reachable_nodes(&self) -> usize {
        self.localiser.reachable_nodes()
    }

    pub fn method(&self) -> Method {
        self.policy.method()
    }

    /// The command for what the robot sees, for a robot stepping `rate` times a second. `moved` is
    /// the distance odometry saw since the previous frame, when the robot reports odometry: with it
    /// a robot pushing against something it was steered into backs out ([`StallRecovery`]).
    pub fn step(&mut self, sight: &Sight, moved: Option<f64>, rate: f64, goal_tolerance: f64) -> Step {
        let mut step = self.step_controller(sight, rate, goal_tolerance);
        if let Some(moved) = moved
            && !step.reached
            && rate > 0.0
        {
            let proposed = step.command.per_step(rate);
            // Never at the goal here: the loop stops there itself (`reached`), so it never searches.
            let (linear, angular) = self.recovery.command(moved as f32, proposed, false);
            // Replaced only when the recovery overrides it (no f32 round trip otherwise).
            if (linear, angular) != proposed {
                step.command = Velocity::from_step(linear, angular, rate);
            }
        }
        step
    }

    fn step_controller(&mut self, sight: &Sight, rate: f64, goal_tolerance: f64) -> Step {
        let mut timings = StageSeconds::new();
        let localised = self
            .localiser
            .localise(sight, self.compute.as_ref(), &mut timings);
        let mut step = Step {
            // Nothing matched: turn in place to look around.
            command: Velocity::from_step(0.0, self.search.angular(), rate),
            waypoints: Vec::new(),
            estimate: None,
            reference: None,
            costmap: None,
            timings,
            reached: false,
        };
        let localised = match localised {
            Ok(l) => l,
            Err(e) => {
                tracing::debug!("no costmap: {e}");
                return step;
            }
        };
        step.estimate = localised.costmap.cost_to_go(&localised.pointmap).map(f64::from);
        step.reference = Some(localised.reference);
        if step.estimate.is_some_and(|c| c <= goal_tolerance) {
            step.command = Velocity::ZERO;
            step.reached = true;
        } else {
            let t = Instant::now();
            let steered = self.policy.steer(&localised.costmap, localised.hfov);
            step.timings
                .insert("controller".into(), t.elapsed().as_secs_f64());
            // Nothing reachable in view: the search turn stays.
            if let Some((command, waypoints)) = steered {
                let (linear, angular) = self.search.follow(command);
                step.command = Velocity::from_step(linear, angular, rate);
                step.waypoints = waypoints;
            }
        }
        step.costmap = Some(localised.costmap);
        step
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use mnav_sim::navigation::NavigationMap;

    use super::*;
    use crate::localiser::OracleLocaliser;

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
        let localiser = Box::new(OracleLocaliser::new(nav, scene.clone()));
        let mut pipeline = Pipeline::new(localiser, Method::Analytic).unwrap();
        let sight = Sight {
            image: None,
            ground_truth: Some(setup.start),
        };
        let rate = 10.0;
        // Moving as told: the controller's commands pass; the start of an episode steers forward.
        let first = pipeline.step(&sight, None, rate, 0.0);
        assert!(first.command.linear / rate >= 0.02, "{:?}", first.command);
        let mut passed = pipeline.step(&sight, Some(0.05), rate, 0.0);
        assert!(passed.command.linear > 0.0, "{:?}", passed.command);
        // Odometry reports no motion while the controller keeps driving ahead: after a few frames
        // the command backs the robot up.
        let mut backed_up = false;
        for _ in 0..6 {
            passed = pipeline.step(&sight, Some(0.0), rate, 0.0);
            backed_up |= passed.command.linear < 0.0;
        }
        assert!(backed_up, "never backed up: {:?}", passed.command);
    }

    #[test]
    fn a_localiser_without_what_it_needs_turns_to_look_around() {
        let scene = Arc::new(mnav_sim::house::procedural_house(
            3,
            mnav_sim::house::HouseSize::Small,
        ));
        let config = mnav_sim::teach::TeachConfig::default();
        let geodesics = mnav_sim::route::route_planner(&scene, &config.robot);
        let setup = mnav_sim::episode::setup_episode(
            &scene,
            &geodesics,
            &config,
            mnav_sim::episode::Task::Imitate,
            0,
        )
        .unwrap();
        let nav = NavigationMap::build(&scene, &setup, &config).unwrap();
        let mut pipeline =
            Pipeline::new(Box::new(OracleLocaliser::new(nav, scene)), Method::Analytic).unwrap();
        // The oracle needs the ground-truth pose: a camera image alone gives no costmap.
        let rgb = vec![0u8; 4 * 3 * 3];
        let sight = Sight {
            image: Some(crate::localiser::CameraImage {
                rgb: &rgb,
                width: 4,
                height: 3,
                hfov: None,
                intrinsics: None,
                depth: None,
            }),
            ground_truth: None,
        };
        let step = pipeline.step(&sight, None, 10.0, 0.0);
        assert!(step.costmap.is_none() && step.estimate.is_none());
        assert_eq!(
            step.command,
            Velocity::from_step(0.0, crate::controllers::SEARCH_TURN, 10.0)
        );
        assert!(matches!(
            Pipeline::new(
                Box::new(OracleLocaliser::new(
                    NavigationMap::build(
                        &mnav_sim::house::procedural_house(3, mnav_sim::house::HouseSize::Small),
                        &setup,
                        &config
                    )
                    .unwrap(),
                    Arc::new(mnav_sim::house::procedural_house(
                        3,
                        mnav_sim::house::HouseSize::Small
                    ))
                )),
                Method::ImageRelative
            ),
            Err(NavError::Unsupported { .. })
        ));
    }
}
