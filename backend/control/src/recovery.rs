//! Getting unstuck: a controller that only reads a costmap cannot see how close a wall is, so when
//! its rollout points into a door jamb or a wall end the robot pushes against it for the rest of the
//! episode (the dominant failure of the learnt controllers in `eval`, 2026-12-13: 200–290 of 300
//! steps in collision). [`StallRecovery`] watches odometry instead: after a few steps in which the
//! robot was told to move forward but hardly moved, it backs up a little and turns away, then hands
//! control back. The same wrapper serves every method of the evaluation, learnt or not.
//!
//! A stall (or dithering in place) where the controller's own costmap says the goal is reached
//! ([`StallRecovery::command`]'s `at_goal`) is different: the robot found the goal object, against
//! a face the evaluation's goal point is not beside (it is one free spot next to the object), and
//! backing up and turning a little only brings it back to the same spot. There the recovery
//! searches round the object instead: it backs up, turns about 70° to one side and then follows the
//! object's outline for up to 2 m (curving back toward it while free, turning away while sliding
//! along it, a short turn away where blocked head-on) before handing back. The side is kept for the
//! episode until a whole search goes by without the episode ending; the next one goes round the
//! other way.
//!
//! A stall soon after a recovery (the robot drove less than [`RecoveryConfig::repeat_distance`]
//! since) is the same obstacle again: the controller steered straight back into the door jamb it
//! was backed away from (houses 10007 and 10012 in `eval --matcher rgbd`, 2026-12-24: back up, turn,
//! back into the jamb, for the rest of the episode). A repeat turns to the other side from the
//! last recovery and then drives on along the new heading for a while (longer with each repeat),
//! so the robot comes back to the controller beside the obstacle rather than in front of it.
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
    /// At the goal (see the module notes): steps turning (at `turn_speed`) after backing up, and
    /// then steps following the object's outline (at `back_speed`).
    pub search_turn_steps: usize,
    pub search_steps: usize,
    /// While a search drives, it curves back toward the object at this many radians per step.
    pub search_curve: f32,
    /// Steps turning away (at `turn_speed`) when a search's drive is blocked, before driving on.
    pub search_bump_steps: usize,
    /// A stall after the robot drove less than this far (metres) since the last recovery handed
    /// back is a repeat (see the module notes).
    pub repeat_distance: f32,
    /// Steps driving straight on (at `back_speed`) after a repeat's turn, times the number of
    /// repeats in a row (at most three times).
    pub escape_steps: usize,
    /// At the goal a search also starts after this many consecutive steps in which the robot moved
    /// less than `stall_fraction · back_speed`, whatever it was told: a controller that believes it
    /// has arrived dithers in place with commands too small to count as stalls.
    pub goal_idle_steps: usize,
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
            search_turn_steps: 12,
            search_steps: 40,
            search_curve: 0.1,
            search_bump_steps: 3,
            repeat_distance: 0.6,
            escape_steps: 4,
            goal_idle_steps: 8,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Driving {
        stalled: usize,
        idle: usize,
    },
    BackingUp {
        left: usize,
        side: f32,
        search: bool,
    },
    Turning {
        left: usize,
        side: f32,
        search: bool,
    },
    /// After a repeat's turn: straight on for `left` more steps, unless blocked.
    Escaping {
        left: usize,
    },
    /// The last leg of a search at the goal: following the object's outline (it is on the side
    /// opposite `side`) for `left` more steps, the next `away` of them turning away from it.
    Searching {
        left: usize,
        side: f32,
        away: usize,
    },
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
    /// The side searches at the goal go to, once one has started.
    search_side: Option<f32>,
    /// Metres driven since the last recovery handed back (`None` before the first one).
    travelled: Option<f32>,
    /// Recoveries in a row that were repeats (see the module notes).
    repeats: usize,
    recoveries: usize,
    searches: usize,
}

impl StallRecovery {
    pub fn new(config: RecoveryConfig) -> Self {
        Self {
            config,
            phase: Phase::Driving { stalled: 0, idle: 0 },
            last_linear: 0.0,
            last_side: -1.0,
            search_side: None,
            travelled: None,
            repeats: 0,
            recoveries: 0,
            searches: 0,
        }
    }

    /// Recoveries started so far (searches at the goal included).
    pub fn recoveries(&self) -> usize {
        self.recoveries
    }

    /// Repeats in a row so far (see the module notes): 0 once a stall is not a repeat.
    pub fn repeats(&self) -> usize {
        self.repeats
    }

    /// Recoveries that were searches at the goal.
    pub fn searches(&self) -> usize {
        self.searches
    }

    /// Whether a recovery manoeuvre is under way (the controller's command is being overridden).
    pub fn recovering(&self) -> bool {
        !matches!(self.phase, Phase::Driving { .. })
    }

    /// The command to send this step: `moved` is the distance odometry saw over the previous step,
    /// `proposed` the controller's command for this one, and `at_goal` whether the controller's
    /// costmap says the goal is reached (its cost to go within the success distance).
    pub fn command(&mut self, moved: f32, proposed: (f32, f32), at_goal: bool) -> (f32, f32) {
        let c = &self.config;
        let commanded = self.last_linear;
        let stalled_step = commanded >= c.min_command && moved < c.stall_fraction * commanded;
        // Under a quarter of a backing-up step: blocked behind, or (at the goal) dithering in place.
        let barely_moved = moved < c.stall_fraction * c.back_speed;
        self.phase = match self.phase {
            Phase::Driving { stalled, idle } => {
                let stalled = if stalled_step { stalled + 1 } else { 0 };
                let idle = if at_goal && barely_moved { idle + 1 } else { 0 };
                if let Some(travelled) = &mut self.travelled {
                    *travelled += moved;
                }
                if stalled >= c.stall_steps || idle >= c.goal_idle_steps {
                    // Turn toward the side the controller was steering; with no side, alternate.
                    // A search keeps the side it first took; a repeat takes the other side.
                    let steered = if proposed.1 > 1e-3 {
                        1.0
                    } else if proposed.1 < -1e-3 {
                        -1.0
                    } else {
                        -self.last_side
                    };
                    let repeat = !at_goal && self.travelled.is_some_and(|t| t < c.repeat_distance);
                    self.repeats = if repeat { self.repeats + 1 } else { 0 };
                    let side = match (at_goal, self.search_side) {
                        (true, Some(side)) => side,
                        (true, None) => *self.search_side.insert(steered),
                        (false, _) if repeat => -self.last_side,
                        (false, _) => steered,
                    };
                    self.last_side = side;
                    self.recoveries += 1;
                    self.searches += usize::from(at_goal);
                    Phase::BackingUp {
                        left: c.back_steps,
                        side,
                        search: at_goal,
                    }
                } else {
                    Phase::Driving { stalled, idle }
                }
            }
            // Blocked behind as well: go straight to turning.
            Phase::BackingUp { side, search, .. } if barely_moved => Phase::Turning {
                left: self.turn_steps(search),
                side,
                search,
            },
            // The escape is blocked: hand back (the next stall is a repeat again).
            Phase::Escaping { .. } if stalled_step => hand_back(&mut self.travelled),
            // The search's drive is blocked: end it, and search the other way next time.
            Phase::Searching { left, side, away: 0 } if stalled_step => Phase::Searching {
                left,
                side,
                away: c.search_bump_steps,
            },
            phase => phase,
        };
        let (command, next) = match self.phase {
            Phase::Driving { .. } => (proposed, self.phase),
            Phase::BackingUp { left, side, search } => {
                let next = if left > 1 {
                    Phase::BackingUp {
                        left: left - 1,
                        side,
                        search,
                    }
                } else {
                    Phase::Turning {
                        left: self.turn_steps(search),
                        side,
                        search,
                    }
                };
                ((-c.back_speed, 0.0), next)
            }
            Phase::Turning { left, side, search } => {
                let next = match (left > 1, search) {
                    (true, _) => Phase::Turning {
                        left: left - 1,
                        side,
                        search,
                    },
                    (false, true) if c.search_steps > 0 => Phase::Searching {
                        left: c.search_steps,
                        side,
                        away: 0,
                    },
                    (false, false) if self.repeats > 0 && c.escape_steps > 0 => Phase::Escaping {
                        left: c.escape_steps * self.repeats.min(3),
                    },
                    (false, _) => hand_back(&mut self.travelled),
                };
                ((0.0, side * c.turn_speed), next)
            }
            Phase::Escaping { left } => {
                let next = if left > 1 {
                    Phase::Escaping { left: left - 1 }
                } else {
                    hand_back(&mut self.travelled)
                };
                ((c.back_speed, 0.0), next)
            }
            Phase::Searching { left, side, away } => {
                let next = if left > 1 {
                    Phase::Searching {
                        left: left - 1,
                        side,
                        away: away.saturating_sub(1),
                    }
                } else {
                    // The whole search went by without the episode ending: the goal point is
                    // not that way round.
                    self.search_side = self.search_side.map(|s| -s);
                    hand_back(&mut self.travelled)
                };
                // Sliding along something (moved, but clearly less than commanded): turn away a
                // little so the drive runs along it; free: curve back toward the object.
                let sliding = commanded >= c.min_command && moved < 0.9 * commanded;
                let command = if away > 0 {
                    (0.0, side * c.turn_speed)
                } else if sliding {
                    (c.back_speed, side * c.search_curve)
                } else {
                    (c.back_speed, -side * c.search_curve)
                };
                (command, next)
            }
        };
        self.phase = next;
        // Backing up is judged by its own test above, not as a stalled forward command.
        self.last_linear = command.0.max(0.0);
        command
    }

    fn turn_steps(&self, search: bool) -> usize {
        if search {
            self.config.search_turn_steps
        } else {
            self.config.turn_steps
        }
    }
}

/// Control goes back to the controller: what it drives from here tells a repeat.
fn hand_back(travelled: &mut Option<f32>) -> Phase {
    *travelled = Some(0.0);
    Phase::Driving { stalled: 0, idle: 0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_commands_through_while_the_robot_moves() {
        let mut r = StallRecovery::new(RecoveryConfig::default());
        for _ in 0..50 {
            assert_eq!(r.command(0.05, (0.05, 0.02), false), (0.05, 0.02));
        }
        // Small commands never count as stalls (turning in place, arriving).
        for _ in 0..50 {
            assert_eq!(r.command(0.0, (0.005, 0.1), false), (0.005, 0.1));
        }
        assert_eq!(r.recoveries(), 0);
    }

    #[test]
    fn a_stall_backs_up_then_turns_toward_the_controllers_side() {
        let config = RecoveryConfig::default();
        let mut r = StallRecovery::new(config.clone());
        // The first command has nothing to be judged against; then four stalled steps.
        assert_eq!(r.command(0.0, (0.05, 0.0), false), (0.05, 0.0));
        for _ in 1..config.stall_steps {
            assert_eq!(r.command(0.001, (0.05, 0.0), false), (0.05, 0.0));
        }
        assert_eq!(r.command(0.001, (0.05, 0.03), false), (-0.05, 0.0));
        assert!(r.recovering());
        for _ in 1..config.back_steps {
            assert_eq!(r.command(0.05, (0.05, -0.1), false), (-0.05, 0.0));
        }
        for _ in 0..config.turn_steps {
            assert_eq!(
                r.command(0.0, (0.05, -0.1), false),
                (0.0, 0.1),
                "left, as steered at the stall"
            );
        }
        assert!(!r.recovering());
        assert_eq!(r.command(0.0, (0.05, -0.1), false), (0.05, -0.1));
        assert_eq!(r.recoveries(), 1);
    }

    #[test]
    fn blocked_behind_skips_to_the_turn_and_sides_alternate_without_a_hint() {
        let config = RecoveryConfig::default();
        let mut r = StallRecovery::new(config.clone());
        r.command(0.0, (0.05, 0.0), false);
        for _ in 1..config.stall_steps {
            r.command(0.0, (0.05, 0.0), false);
        }
        let first = r.command(0.0, (0.05, 0.0), false);
        assert_eq!(first, (-0.05, 0.0));
        // Did not move backward: turn now.
        let (v, w) = r.command(0.0, (0.05, 0.0), false);
        assert_eq!(v, 0.0);
        let first_side = w.signum();
        for _ in 1..config.turn_steps {
            r.command(0.0, (0.05, 0.0), false);
        }
        // Stall again: the other side.
        r.command(0.0, (0.05, 0.0), false);
        for _ in 1..config.stall_steps {
            r.command(0.0, (0.05, 0.0), false);
        }
        assert_eq!(r.command(0.0, (0.05, 0.0), false), (-0.05, 0.0));
        let (_, w) = r.command(0.0, (0.05, 0.0), false);
        assert_eq!(w.signum(), -first_side);
        assert_eq!(r.recoveries(), 2);
    }

    /// One step of driving, then stalls until a recovery starts, and checks that the recovery backs
    /// up for its full length.
    fn stall_and_back_up(
        r: &mut StallRecovery,
        config: &RecoveryConfig,
        proposed: (f32, f32),
        at_goal: bool,
    ) {
        r.command(0.05, proposed, at_goal);
        for _ in 1..config.stall_steps {
            r.command(0.001, proposed, at_goal);
        }
        let back_up = (-config.back_speed, 0.0);
        assert_eq!(
            r.command(0.001, proposed, at_goal),
            back_up,
            "the recovery starts"
        );
        for _ in 1..config.back_steps {
            assert_eq!(r.command(0.05, proposed, at_goal), back_up);
        }
    }

    #[test]
    fn a_stall_at_the_goal_searches_round_it_on_one_side() {
        let config = RecoveryConfig::default();
        let mut r = StallRecovery::new(config.clone());
        stall_and_back_up(&mut r, &config, (0.05, -0.02), true);
        // A longer turn than an ordinary recovery's, to the side steered at the stall (right), so
        // the object is on the left.
        for _ in 0..config.search_turn_steps {
            assert_eq!(r.command(0.0, (0.05, 0.0), true), (0.0, -0.1));
        }
        let mut budget = config.search_steps;
        // Then a drive curving back toward the object (left), whatever the controller says ...
        assert_eq!(r.command(0.0, (0.0, -0.1), true), (0.05, 0.1));
        assert_eq!(r.command(0.05, (0.0, -0.1), true), (0.05, 0.1));
        // ... away from it (right) while sliding along it ...
        assert_eq!(r.command(0.03, (0.0, -0.1), true), (0.05, -0.1));
        // ... and, blocked head-on, a short turn away before driving on.
        for _ in 0..config.search_bump_steps {
            assert_eq!(r.command(0.001, (0.0, -0.1), true), (0.0, -0.1));
        }
        assert_eq!(r.command(0.0, (0.0, -0.1), true), (0.05, 0.1));
        budget -= 4 + config.search_bump_steps;
        for _ in 0..budget {
            assert!(r.recovering());
            r.command(0.05, (0.0, -0.1), true);
        }
        // The whole search went by: control goes back, and the next search goes round the other
        // way (left), whatever the controller steers.
        assert!(!r.recovering());
        assert_eq!(r.command(0.05, (0.05, 0.1), true), (0.05, 0.1));
        stall_and_back_up(&mut r, &config, (0.05, -0.1), true);
        assert_eq!(r.command(0.0, (0.05, -0.1), true), (0.0, 0.1));
        assert_eq!((r.recoveries(), r.searches()), (2, 2));
    }

    #[test]
    fn a_stall_away_from_the_goal_is_the_short_recovery() {
        let config = RecoveryConfig::default();
        let mut r = StallRecovery::new(config.clone());
        stall_and_back_up(&mut r, &config, (0.05, 0.02), false);
        for _ in 0..config.turn_steps {
            assert_eq!(r.command(0.0, (0.05, 0.0), false), (0.0, 0.1));
        }
        assert!(!r.recovering());
        assert_eq!(r.command(0.0, (0.05, 0.0), false), (0.05, 0.0));
        assert_eq!((r.recoveries(), r.searches()), (1, 0));
    }

    #[test]
    fn a_stall_soon_after_a_recovery_turns_the_other_way_and_drives_on() {
        let config = RecoveryConfig::default();
        let mut r = StallRecovery::new(config.clone());
        let left = (0.05, 0.02);
        let turn = |r: &mut StallRecovery, side: f32| {
            for _ in 0..config.turn_steps {
                assert_eq!(r.command(0.0, left, false), (0.0, side * config.turn_speed));
            }
        };
        // The first stall: back up, turn the way the controller steered (left), hand back.
        stall_and_back_up(&mut r, &config, left, false);
        turn(&mut r, 1.0);
        assert!(!r.recovering());
        assert_eq!(r.repeats(), 0);
        // Steered straight back into it (0.2 m driven): a repeat turns right, whatever the
        // controller steers, then drives straight on.
        for _ in 0..3 {
            assert_eq!(r.command(0.05, left, false), left);
        }
        stall_and_back_up(&mut r, &config, left, false);
        assert_eq!(r.repeats(), 1);
        turn(&mut r, -1.0);
        for k in 0..config.escape_steps {
            assert_eq!(
                r.command(0.05, left, false),
                (config.back_speed, 0.0),
                "escape step {k}"
            );
        }
        assert!(!r.recovering());
        // Again: left this time, and a longer escape, until it runs into something.
        stall_and_back_up(&mut r, &config, left, false);
        assert_eq!(r.repeats(), 2);
        turn(&mut r, 1.0);
        for _ in 0..config.escape_steps {
            assert_eq!(r.command(0.05, left, false), (config.back_speed, 0.0));
        }
        assert_eq!(r.command(0.001, left, false), left, "blocked: control goes back");
        assert!(!r.recovering());
        // After driving on more than `repeat_distance`, a stall is a first one again.
        let steps = (config.repeat_distance / 0.05).ceil() as usize + 1;
        for _ in 0..steps {
            assert_eq!(r.command(0.05, (0.05, -0.02), false), (0.05, -0.02));
        }
        stall_and_back_up(&mut r, &config, (0.05, -0.02), false);
        assert_eq!(r.repeats(), 0);
        for _ in 0..config.turn_steps {
            assert_eq!(
                r.command(0.0, left, false),
                (0.0, -config.turn_speed),
                "as steered"
            );
        }
        assert!(!r.recovering());
        assert_eq!(r.recoveries(), 4);
    }

    #[test]
    fn dithering_in_place_at_the_goal_starts_a_search_and_elsewhere_does_not() {
        let config = RecoveryConfig::default();
        // Tiny forward commands, turning left and right in turn; the robot hardly moves.
        let dithering = |k: usize| (0.005, if k.is_multiple_of(2) { 0.1 } else { -0.1 });
        let dither = |r: &mut StallRecovery, k: usize, at_goal: bool| r.command(0.001, dithering(k), at_goal);
        let mut away = StallRecovery::new(config.clone());
        for k in 0..100 {
            assert_eq!(dither(&mut away, k, false), dithering(k));
        }
        assert_eq!(away.recoveries(), 0);
        let mut r = StallRecovery::new(config.clone());
        for k in 0..config.goal_idle_steps - 1 {
            assert!(!r.recovering(), "step {k}");
            dither(&mut r, k, true);
        }
        assert_eq!(dither(&mut r, 0, true), (-0.05, 0.0));
        assert_eq!(r.searches(), 1);
    }
}
