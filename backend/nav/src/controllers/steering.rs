//! The baselines' shared steering: toward a bearing, and the bearing of a costmap's lowest costs.

use mnav_control::{FollowerConfig, waypixel_goalness};
use mnav_core::WayPixelCostmap;

use mnav_control::encoding::INPUT_HW;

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

    /// The analytic baseline's step: toward the lowest costs of `costmap` (a camera of horizontal
    /// field of view `hfov`); `None` when nothing there is reachable.
    pub fn toward_lowest_costs(&self, costmap: &WayPixelCostmap, hfov: f32) -> Option<(f32, f32)> {
        lowest_cost_bearing(&waypixel_goalness(costmap), hfov).map(|bearing| self.command(bearing, true))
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

#[cfg(test)]
mod tests {
    use super::*;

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
