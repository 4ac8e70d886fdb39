//! Getting unstuck: a controller that only reads a costmap cannot see how close a wall is, so when
//! its rollout points into a door jamb or a wall end the robot pushes against it for the rest of the
//! episode (the dominant failure of the learnt controllers in `eval`, 2026-12-13: 200–290 of 300
//! steps in collision). [`StallRecovery`] watches odometry instead: after a few steps in which the
//! robot was told to move forward but hardly moved, it backs up a little and turns away, then hands
//! control back. The same wrapper serves every method of the evaluation, learnt or not.
//!
//! Units: metres and radians per control step, ROS sign conventions (positive angular = left).

use serde::{Deserialize, Serialize};

/// When a robot counts as stalled and what the recovery does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecoveryConfig {
    /// Consecutive stalled steps that start a recovery.
    pub stall_steps: usize,
    /// A step is stalled when the robot moved less than this fraction of the forward motion it was
    /// commanded (commands below `min_command` never count).
    pub stall_fraction: f32,
    /// Forward commands (metres per step) too small to judge a stall by.
    pub min_command: f32,
    /// Steps backing up, at `back_speed` metres per step.
    pub back_steps: usize,
    pub back_speed: f32,
    /// Steps turning in place afterwards, at `turn_speed` radians per step.
    pub turn_steps: usize,
    pub turn_speed: f32,
}

impl Default for RecoveryConfig {
    fn default() -> Self {
        Self {
            stall_steps: 4,
            stall_fraction: 0.25,
            min_command: 0.01,
            back_steps: 6,
            back_speed: 0.05,
            turn_steps: 6,
            turn_speed: 0.1,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Driving { stalled: usize },
    BackingUp { left: usize, side: f32 },
    Turning { left: usize, side: f32 },
}

/// The stall watcher and its recovery manoeuvre (see the module notes).
#[derive(Debug, Clone)]
pub struct StallRecovery {
    config: RecoveryConfig,
    phase: Phase,
    /// The forward motion commanded at the previous step (what `moved` is compared with).
    last_linear: f32,
    /// The side of the last recovery's turn, alternated when the controller gives no side.
    last_side: f32,
    recoveries: usize,
}

impl StallRecovery {
    pub fn new(config: RecoveryConfig) -> Self {
        Self {
            config,
            phase: Phase::Driving { stalled: 0 },
            last_linear: 0.0,
            last_side: -1.0,
            recoveries: 0,
        }
    }

    /// Recoveries started so far.
    pub fn recoveries(&self) -> usize {
        self.recoveries
    }

    /// Whether a recovery manoeuvre is under way (the controller's command is being overridden).
    pub fn recovering(&self) -> bool {
        !matches!(self.phase, Phase::Driving { .. })
    }

    /// The command to send this step: `moved` is the distance odometry saw over the previous step,
    /// `proposed` the controller's command for this one.
    pub fn command(&mut self, moved: f32, proposed: (f32, f32)) -> (f32, f32) {
        let c = &self.config;
        let commanded = self.last_linear;
        let stalled_step = commanded >= c.min_command && moved < c.stall_fraction * commanded;
        self.phase = match self.phase {
            Phase::Driving { stalled } => {
                let stalled = if stalled_step { stalled + 1 } else { 0 };
                if stalled >= c.stall_steps {
                    // Turn toward the side the controller was steering; with no side, alternate.
                    let side = if proposed.1 > 1e-3 {
                        1.0
                    } else if proposed.1 < -1e-3 {
                        -1.0
                    } else {
                        -self.last_side
                    };
                    self.last_side = side;
                    self.recoveries += 1;
                    Phase::BackingUp {
                        left: c.back_steps,
                        side,
                    }
                } else {
                    Phase::Driving { stalled }
                }
            }
            // Blocked behind as well: go straight to turning.
            Phase::BackingUp { side, .. } if moved < c.stall_fraction * c.back_speed => Phase::Turning {
                left: c.turn_steps,
                side,
            },
            phase => phase,
        };
        let (command, next) = match self.phase {
            Phase::Driving { .. } => (proposed, self.phase),
            Phase::BackingUp { left, side } => {
                let next = if left > 1 {
                    Phase::BackingUp { left: left - 1, side }
                } else {
                    Phase::Turning {
                        left: c.turn_steps,
                        side,
                    }
                };
                ((-c.back_speed, 0.0), next)
            }
            Phase::Turning { left, side } => {
                let next = if left > 1 {
                    Phase::Turning { left: left - 1, side }
                } else {
                    Phase::Driving { stalled: 0 }
                };
                ((0.0, side * c.turn_speed), next)
            }
        };
        self.phase = next;
        // Backing up is judged by its own test above, not as a stalled forward command.
        self.last_linear = command.0.max(0.0);
        command
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_commands_through_while_the_robot_moves() {
        let mut r = StallRecovery::new(RecoveryConfig::default());
        for _ in 0..50 {
            assert_eq!(r.command(0.05, (0.05, 0.02)), (0.05, 0.02));
        }
        // Small commands never count as stalls (turning in place, arriving).
        for _ in 0..50 {
            assert_eq!(r.command(0.0, (0.005, 0.1)), (0.005, 0.1));
        }
        assert_eq!(r.recoveries(), 0);
    }

    #[test]
    fn a_stall_backs_up_then_turns_toward_the_controllers_side() {
        let config = RecoveryConfig::default();
        let mut r = StallRecovery::new(config.clone());
        // The first command has nothing to be judged against; then four stalled steps.
        assert_eq!(r.command(0.0, (0.05, 0.0)), (0.05, 0.0));
        for _ in 1..config.stall_steps {
            assert_eq!(r.command(0.001, (0.05, 0.0)), (0.05, 0.0));
        }
        assert_eq!(r.command(0.001, (0.05, 0.03)), (-0.05, 0.0));
        assert!(r.recovering());
        for _ in 1..config.back_steps {
            assert_eq!(r.command(0.05, (0.05, -0.1)), (-0.05, 0.0));
        }
        for _ in 0..config.turn_steps {
            assert_eq!(
                r.command(0.0, (0.05, -0.1)),
                (0.0, 0.1),
                "left, as steered at the stall"
            );
        }
        assert!(!r.recovering());
        assert_eq!(r.command(0.0, (0.05, -0.1)), (0.05, -0.1));
        assert_eq!(r.recoveries(), 1);
    }

    #[test]
    fn blocked_behind_skips_to_the_turn_and_sides_alternate_without_a_hint() {
        let config = RecoveryConfig::default();
        let mut r = StallRecovery::new(config.clone());
        r.command(0.0, (0.05, 0.0));
        for _ in 1..config.stall_steps {
            r.command(0.0, (0.05, 0.0));
        }
        let first = r.command(0.0, (0.05, 0.0));
        assert_eq!(first, (-0.05, 0.0));
        // Did not move backward: turn now.
        let (v, w) = r.command(0.0, (0.05, 0.0));
        assert_eq!(v, 0.0);
        let first_side = w.signum();
        for _ in 1..config.turn_steps {
            r.command(0.0, (0.05, 0.0));
        }
        // Stall again: the other side.
        r.command(0.0, (0.05, 0.0));
        for _ in 1..config.stall_steps {
            r.command(0.0, (0.05, 0.0));
        }
        assert_eq!(r.command(0.0, (0.05, 0.0)), (-0.05, 0.0));
        let (_, w) = r.command(0.0, (0.05, 0.0));
        assert_eq!(w.signum(), -first_side);
        assert_eq!(r.recoveries(), 2);
    }
}
