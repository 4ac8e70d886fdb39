//! The stall recovery on top of any controller: odometry (the pose change since the last step)
//! tells when the robot is pushing against something, and the recovery backs it out.

use mnav_control::{RecoveryConfig, StallRecovery};
use mnav_protocol::api::Velocity;
use mnav_sim::episode::{Controller, Observation, SUCCESS_DISTANCE};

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

    fn act(&mut self, observation: &Observation) -> Velocity {
        let pose = observation.pose;
        let moved = self.last_pose.map_or(0.0, |p| (pose.x - p.x).hypot(pose.z - p.z));
        self.last_pose = Some(pose);
        let proposed = self.inner.act(observation);
        let at_goal = self.inner.cost_to_go().is_some_and(|c| c <= SUCCESS_DISTANCE);
        // The recovery's limits are the robot's, per step.
        let step = proposed.per_step(observation.rate_hz());
        let command = self.recovery.command(moved, step, at_goal);
        if command == step {
            return proposed;
        }
        tracing::debug!(
            "step {}: stalled; recovering (cost to go {:?}, {} searches at the goal)",
            observation.step,
            self.inner.cost_to_go(),
            self.recovery.searches()
        );
        observation.per_step(command.0, command.1)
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

impl std::fmt::Debug for Recovering<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recovering")
            .field("recovery", &self.recovery)
            .field("last_pose", &self.last_pose)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            fn act(&mut self, observation: &Observation) -> Velocity {
                observation.per_step(0.05, 0.0)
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
                let (v, w) = controller
                    .act(&Observation {
                        pose,
                        step,
                        setup: &setup,
                    })
                    .per_step(mnav_sim::episode::STEP_RATE_HZ);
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
}
