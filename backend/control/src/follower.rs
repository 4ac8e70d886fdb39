//! Waypoints → velocity, as the published evaluation drives the simulated robot: turn toward one
//! waypoint of the rollout (clipped) and move forward in proportion to how far ahead one waypoint is
//! (clipped), optionally smoothed by a moving average over the last few commands.
//!
//! The published MASt3R-Nav rule takes both from waypoint 5 (1.2 m ahead). Aiming that far cuts
//! corners: driven by the ground-truth rollouts themselves (`eval --methods labels`), it pushes the
//! robot head-on into wall ends and door jambs, where it stays (2026-12-13, 5 held-out houses, no
//! noise: success 40 % Imitate, 67 % Shortcut, 60 % Reverse). Turning toward waypoint 2 (0.6 m)
//! while keeping waypoint 5's speed reaches the goal in every episode (8 houses, all four tasks), so
//! that is the default here; [`FollowerConfig::published`] keeps the published rule.
//!
//! Units: waypoints in the network's units ([`WAYPOINT_SPACING`] metres, x forward, y left); the
//! command in metres and radians per control step, ROS sign conventions (positive angular = left).

use std::collections::VecDeque;

use mnav_core::Waypoint;
use serde::{Deserialize, Serialize};

use crate::network::{WAYPOINT_SPACING, WAYPOINTS};

/// Follower settings. Defaults: steer toward waypoint 2, speed from waypoint 5, no smoothing, 0.05 m
/// and 0.1 rad per step (see the module notes; [`FollowerConfig::published`] is the published rule).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FollowerConfig {
    /// Which waypoint to turn toward (0-based; the published MASt3R-Nav uses 5, ObjectReact the
    /// last, 9).
    pub waypoint_index: usize,
    /// Which waypoint's forward distance sets the speed (the published rules use the same as
    /// `waypoint_index`).
    #[serde(default = "default_speed_waypoint")]
    pub speed_waypoint_index: usize,
    /// Largest forward motion per step (metres).
    pub max_linear: f32,
    /// Largest turn per step (radians).
    pub max_angular: f32,
    /// Forward motion per step per metre of the waypoint's forward distance.
    pub linear_gain: f32,
    /// Commands averaged (1 = none; the published ObjectReact uses 5).
    pub smoothing: usize,
    /// While the steering waypoint is behind the robot, keep turning the way the turn began instead
    /// of following the sign of its sideways offset (see [`WaypointFollower::command`]).
    #[serde(default)]
    pub commit_turn_around: bool,
}

fn default_speed_waypoint() -> usize {
    5
}

impl FollowerConfig {
    /// The published MASt3R-Nav evaluation: waypoint 5 for both the turn and the speed.
    pub fn published() -> Self {
        Self {
            waypoint_index: 5,
            commit_turn_around: false,
            ..Self::default()
        }
    }
}

impl Default for FollowerConfig {
    fn default() -> Self {
        Self {
            waypoint_index: 2,
            speed_waypoint_index: default_speed_waypoint(),
            max_linear: 0.05,
            max_angular: 0.1,
            // The published `v = min(x / 100, 0.05)` with x in 0.2 m units.
            linear_gain: 1.0 / (100.0 * WAYPOINT_SPACING),
            smoothing: 1,
            commit_turn_around: true,
        }
    }
}

/// Turns rollouts into commands.
#[derive(Debug, Clone)]
pub struct WaypointFollower {
    config: FollowerConfig,
    history: VecDeque<(f32, f32)>,
    /// The sign of the turn in progress while the steering waypoint is behind.
    turning_around: Option<f32>,
}

impl WaypointFollower {
    pub fn new(config: FollowerConfig) -> Self {
        Self {
            config,
            history: VecDeque::new(),
            turning_around: None,
        }
    }

    pub fn config(&self) -> &FollowerConfig {
        &self.config
    }

    /// Forgets the smoothing history (a new episode).
    pub fn reset(&mut self) {
        self.history.clear();
        self.turning_around = None;
    }

    /// The command for one rollout of `[x, y, cos, sin]` waypoints (network units).
    pub fn command(&mut self, waypoints: &[Waypoint]) -> (f32, f32) {
        let clamp_index = |i: usize| i.min(WAYPOINTS - 1).min(waypoints.len().saturating_sub(1));
        let (Some(&Waypoint { x, y, .. }), Some(&Waypoint { x: ahead, .. })) = (
            waypoints.get(clamp_index(self.config.waypoint_index)),
            waypoints.get(clamp_index(self.config.speed_waypoint_index)),
        ) else {
            return (0.0, 0.0);
        };
        let (x, y, ahead) = (
            x * WAYPOINT_SPACING,
            y * WAYPOINT_SPACING,
            ahead * WAYPOINT_SPACING,
        );
        // A goal behind the robot is reached by turning either way; a learnt rollout there averages
        // the two and flips the sign of its small sideways offset from step to step, which left the
        // robot dithering on the spot. Committing to the first side until the waypoint is ahead
        // again turns it round.
        let behind = x < 0.0 && self.config.commit_turn_around;
        if !behind {
            self.turning_around = None;
        }
        let angular = if behind {
            let side = *self
                .turning_around
                .get_or_insert(if y < 0.0 { -1.0 } else { 1.0 });
            side * self.config.max_angular
        } else if x == 0.0 && y == 0.0 {
            0.0
        } else {
            y.atan2(x)
                .clamp(-self.config.max_angular, self.config.max_angular)
        };
        let linear = (ahead * self.config.linear_gain).clamp(0.0, self.config.max_linear);
        let window = self.config.smoothing.max(1);
        self.history.push_back((linear, angular));
        while self.history.len() > window {
            self.history.pop_front();
        }
        let n = self.history.len() as f32;
        let (sl, sa) = self
            .history
            .iter()
            .fold((0.0, 0.0), |(a, b), &(l, w)| (a + l, b + w));
        (sl / n, sa / n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(x_step: f32, y_step: f32) -> Vec<Waypoint> {
        (1..=WAYPOINTS)
            .map(|i| Waypoint::new(x_step * i as f32, y_step * i as f32, 1.0, 0.0))
            .collect()
    }

    #[test]
    fn published_rule() {
        let mut f = WaypointFollower::new(FollowerConfig::published());
        // Waypoint 5 of a straight rollout 1 unit apart: 6 units = 1.2 m ahead → min(6/100, 0.05).
        assert_eq!(f.command(&straight(1.0, 0.0)), (0.05, 0.0));
        // Slow: 0.2 units apart → x = 1.2 → 0.012 m per step.
        let (v, w) = f.command(&straight(0.2, 0.0));
        assert!((v - 0.012).abs() < 1e-6 && w == 0.0);
        // Left turn, clipped at 0.1 rad; behind the robot: no forward motion.
        assert_eq!(f.command(&straight(0.0, 1.0)), (0.0, 0.1));
        assert_eq!(f.command(&straight(-1.0, -0.1)), (0.0, -0.1));
        assert_eq!(f.command(&[]), (0.0, 0.0));
    }

    #[test]
    fn default_turns_toward_waypoint_2_at_waypoint_5s_speed() {
        let mut f = WaypointFollower::new(FollowerConfig::default());
        // A rollout that first swings right, then comes back ahead (round a wall's end): the turn
        // follows waypoint 2 (right), the speed waypoint 5 (1.2 m ahead → the 0.05 m cap).
        let mut rollout = straight(1.0, 0.0);
        for (i, w) in rollout.iter_mut().enumerate().take(4) {
            w.y = -(i as f32 + 1.0);
        }
        let (v, w) = f.command(&rollout);
        assert_eq!(v, 0.05);
        assert!((w + 0.1).abs() < 1e-6, "turns right, clipped: {w}");
        // Short rollouts clamp both indices to the last waypoint.
        let (v, w) = f.command(&straight(1.0, 0.0)[..2]);
        assert!((v - 0.02).abs() < 1e-6 && w == 0.0, "{v} {w}");
    }

    #[test]
    fn smoothing_averages_the_last_commands() {
        let mut f = WaypointFollower::new(FollowerConfig {
            smoothing: 2,
            ..Default::default()
        });
        assert_eq!(f.command(&straight(0.0, 1.0)), (0.0, 0.1));
        let (v, w) = f.command(&straight(0.0, -1.0));
        assert_eq!((v, w), (0.0, 0.0));
        f.reset();
        assert_eq!(f.command(&straight(0.0, -1.0)), (0.0, -0.1));
    }

    #[test]
    fn a_turn_around_keeps_its_side_until_the_waypoint_is_ahead() {
        let mut f = WaypointFollower::new(FollowerConfig::default());
        // Behind and slightly right: turn right, and keep turning right while the sideways offset
        // flips, as long as the waypoint stays behind.
        assert_eq!(f.command(&straight(-0.5, -0.05)), (0.0, -0.1));
        assert_eq!(f.command(&straight(-0.5, 0.05)), (0.0, -0.1));
        assert_eq!(f.command(&straight(-0.5, 0.3)), (0.0, -0.1));
        // Ahead again: the ordinary rule, and the next turn-around chooses afresh.
        let (_, w) = f.command(&straight(1.0, 0.2));
        assert!(w > 0.0, "{w}");
        assert_eq!(f.command(&straight(-0.5, 0.05)), (0.0, 0.1));
        // The published rule follows the sign.
        let mut published = WaypointFollower::new(FollowerConfig::published());
        assert_eq!(published.command(&straight(-0.5, -0.05)), (0.0, -0.1));
        assert_eq!(published.command(&straight(-0.5, 0.05)), (0.0, 0.1));
    }
}
