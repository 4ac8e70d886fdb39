//! Navigation metrics of one episode, in the standard form and in the published code's form.
//!
//! - SPL (Anderson et al. 2018): `S · d₀ / max(d₀, p)`.
//! - Soft-SPL (habitat-lab): `max(0, 1 − d_T / d₀) · d₀ / max(d₀, p)`.
//! - The published ObjectReact / MASt3R-Nav evaluation computes "SPL" as `S · p / max(d₀, p)` (which is
//!   about the success rate) and "Soft-SPL" as 1 on success, else `max(0, 1 − d_T / d₀)`; both are
//!   reported so our numbers can be set beside the paper's tables.
//!
//! `d₀` is the geodesic distance from start to goal, `d_T` the one at the end, `p` the path driven.

use serde::{Deserialize, Serialize};

/// What an episode did, in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub success: bool,
    /// Geodesic distance from the start to the goal (d₀).
    pub shortest_path: f32,
    /// Length of the path driven (p).
    pub path_length: f32,
    /// Geodesic distance from the final position to the goal (d_T).
    pub final_distance: f32,
}

/// All metrics of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub spl: f32,
    pub soft_spl: f32,
    pub spl_published: f32,
    pub soft_spl_published: f32,
}

impl EpisodeOutcome {
    fn efficiency(&self) -> f32 {
        let longest = self.shortest_path.max(self.path_length);
        if longest > 0.0 {
            self.shortest_path / longest
        } else {
            1.0
        }
    }

    fn progress(&self) -> f32 {
        if self.shortest_path > 0.0 {
            (1.0 - self.final_distance / self.shortest_path).max(0.0)
        } else {
            1.0
        }
    }

    pub fn metrics(&self) -> EpisodeMetrics {
        let success = if self.success { 1.0 } else { 0.0 };
        let longest = self.shortest_path.max(self.path_length);
        let published_ratio = if longest > 0.0 {
            self.path_length / longest
        } else {
            1.0
        };
        EpisodeMetrics {
            spl: success * self.efficiency(),
            soft_spl: self.progress() * self.efficiency(),
            spl_published: success * published_ratio,
            soft_spl_published: if self.success { 1.0 } else { self.progress() },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_follow_their_definitions() {
        let perfect = EpisodeOutcome {
            success: true,
            shortest_path: 5.0,
            path_length: 5.0,
            final_distance: 0.5,
        };
        let m = perfect.metrics();
        assert_eq!((m.spl, m.spl_published, m.soft_spl_published), (1.0, 1.0, 1.0));
        assert!((m.soft_spl - 0.9).abs() < 1e-6);

        let detour = EpisodeOutcome {
            success: true,
            shortest_path: 5.0,
            path_length: 10.0,
            final_distance: 0.0,
        };
        let m = detour.metrics();
        assert!((m.spl - 0.5).abs() < 1e-6);
        assert!((m.soft_spl - 0.5).abs() < 1e-6);
        assert_eq!(m.spl_published, 1.0, "the published variant is blind to detours");

        let failed = EpisodeOutcome {
            success: false,
            shortest_path: 8.0,
            path_length: 4.0,
            final_distance: 6.0,
        };
        let m = failed.metrics();
        assert_eq!((m.spl, m.spl_published), (0.0, 0.0));
        assert!((m.soft_spl - 0.25).abs() < 1e-6);
        assert!((m.soft_spl_published - 0.25).abs() < 1e-6);

        let backwards = EpisodeOutcome {
            success: false,
            shortest_path: 5.0,
            path_length: 3.0,
            final_distance: 7.0,
        };
        assert_eq!(backwards.metrics().soft_spl, 0.0);
    }
}
