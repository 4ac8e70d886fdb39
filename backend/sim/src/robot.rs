//! The differential-drive robot: a disc that turns and drives per step, sliding along obstacles.
//!
//! Angular commands follow ROS (REP 103): positive turns left, counter-clockwise seen from above.
//! In this crate's floor frame yaw grows clockwise seen from above (see [`Pose2`]), so a left turn
//! lowers the yaw. Each step turns first, then drives; the drive is split into short sub-steps and
//! a blocked sub-step slides along the obstacle, as Habitat's navmesh `try_step` does: it moves to
//! the free point nearest its target among the projections of the target onto directions turned up
//! to 80° from the heading (a wall's face, its end or a corner alike).
//! A step that moves less than commanded counts as a collision.

use crate::render::Pose2;
use crate::scene::Scene;

/// Size and per-step limits of the robot.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RobotSpec {
    pub radius: f32,
    /// Obstacles lower than this block the robot; higher ones (door lintels) do not.
    pub height: f32,
    /// Largest forward or backward distance per step (metres).
    pub max_linear_step: f32,
    /// Largest turn per step (radians).
    pub max_angular_step: f32,
}

impl Default for RobotSpec {
    /// The published evaluation protocol's limits: 0.05 m and 0.1 rad per step.
    fn default() -> Self {
        Self {
            radius: 0.2,
            height: 0.5,
            max_linear_step: 0.05,
            max_angular_step: 0.1,
        }
    }
}

/// Sliding directions `(cos θ, sin θ)` for θ = 0, ±10°, …, ±80°, nearest the target first.
const SLIDE_DIRECTIONS: [(f32, f32); 17] = {
    let mut out = [(1.0f32, 0.0f32); 17];
    // cos / sin of 10°..80° (const fn trigonometry is not available).
    const COS: [f32; 8] = [
        0.984_807_8,
        0.939_692_6,
        0.866_025_4,
        0.766_044_4,
        0.642_787_6,
        0.5,
        0.342_020_1,
        0.173_648_2,
    ];
    let mut k = 0;
    while k < 8 {
        let (c, s) = (COS[k], COS[7 - k]);
        out[1 + 2 * k] = (c, s);
        out[2 + 2 * k] = (c, -s);
        k += 1;
    }
    out
};

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Distance actually moved (metres).
    pub moved: f32,
    /// Moved less than commanded.
    pub collided: bool,
}

impl RobotSpec {
    /// Whether the robot fits at `p`.
    pub fn fits(&self, scene: &Scene, p: [f32; 2]) -> bool {
        scene.is_free(p, self.radius, self.height)
    }

    /// Applies one (linear, angular) command, clamped to the limits, to `pose`.
    pub fn step(&self, scene: &Scene, pose: &mut Pose2, linear: f32, angular: f32) -> StepOutcome {
        let linear = if linear.is_finite() {
            linear.clamp(-self.max_linear_step, self.max_linear_step)
        } else {
            0.0
        };
        let angular = if angular.is_finite() {
            angular.clamp(-self.max_angular_step, self.max_angular_step)
        } else {
            0.0
        };
        pose.yaw = wrap_angle(pose.yaw - angular);
        let start = pose.position();
        let f = pose.forward();
        let pieces = ((linear.abs() / (self.radius * 0.25)).ceil() as usize).max(1);
        let delta = [f[0] * linear / pieces as f32, f[1] * linear / pieces as f32];
        let mut p = start;
        for _ in 0..pieces {
            let slide = SLIDE_DIRECTIONS.iter().map(|&(cos, sin)| {
                // The target projected onto the direction turned by the angle: length |δ|·cos.
                let d = [cos * delta[0] - sin * delta[1], sin * delta[0] + cos * delta[1]];
                [p[0] + cos * d[0], p[1] + cos * d[1]]
            });
            match slide.into_iter().find(|c| self.fits(scene, *c)) {
                Some(c) => p = c,
                None => break,
            }
        }
        pose.x = p[0];
        pose.z = p[1];
        let moved = ((p[0] - start[0]).powi(2) + (p[1] - start[1]).powi(2)).sqrt();
        StepOutcome {
            moved,
            collided: moved + 1e-4 < linear.abs(),
        }
    }
}

/// An angle in (−π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a.rem_euclid(two_pi);
    if a > std::f32::consts::PI {
        a -= two_pi;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::{HouseSize, procedural_house};
    use proptest::prelude::*;

    fn free_pose(scene: &Scene, robot: &RobotSpec, k: u32) -> Pose2 {
        (0..10_000u32)
            .map(|i| {
                let j = i.wrapping_mul(2_654_435_761).wrapping_add(k);
                let u = (j % 1000) as f32 / 1000.0;
                let v = ((j / 1000) % 1000) as f32 / 1000.0;
                let b = scene.bounds;
                Pose2 {
                    x: b.min[0] + u * b.width(),
                    z: b.min[1] + v * b.depth(),
                    yaw: (j % 628) as f32 / 100.0,
                }
            })
            .find(|p| robot.fits(scene, p.position()))
            .unwrap()
    }

    #[test]
    fn turns_left_with_positive_angular_and_respects_limits() {
        let scene = procedural_house(1, HouseSize::Small);
        let robot = RobotSpec::default();
        let mut pose = free_pose(&scene, &robot, 3);
        let yaw = pose.yaw;
        let out = robot.step(&scene, &mut pose, 0.0, 5.0);
        assert!(
            (wrap_angle(yaw - pose.yaw) - 0.1).abs() < 1e-5,
            "clamped to 0.1 rad, to the left"
        );
        assert_eq!(out.moved, 0.0);
        assert!(!out.collided);
        let before = pose.position();
        let out = robot.step(&scene, &mut pose, 1.0, 0.0);
        assert!(out.moved <= 0.05 + 1e-6);
        let moved = ((pose.x - before[0]).powi(2) + (pose.z - before[1]).powi(2)).sqrt();
        assert!((moved - out.moved).abs() < 1e-5);
    }

    #[test]
    fn driving_into_a_wall_collides_and_slides() {
        let scene = procedural_house(2, HouseSize::Small);
        let robot = RobotSpec::default();
        // Face the west outer wall from close by, at an angle: the robot slides along it.
        let mut pose = Pose2 {
            x: 0.35,
            z: 5.0,
            yaw: std::f32::consts::PI - 0.4,
        };
        if !robot.fits(&scene, pose.position()) {
            pose.z = 3.0;
        }
        assert!(robot.fits(&scene, pose.position()));
        let mut collided = false;
        for _ in 0..40 {
            collided |= robot.step(&scene, &mut pose, 0.05, 0.0).collided;
            assert!(robot.fits(&scene, pose.position()));
        }
        assert!(collided);
        assert!(
            pose.x >= robot.radius - 0.07,
            "never through the wall: x = {}",
            pose.x
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn never_passes_through_obstacles(seed in 0u64..50, start in 0u32..1000, commands in prop::collection::vec((-0.1f32..0.1, -0.2f32..0.2), 1..200)) {
            let scene = procedural_house(seed, HouseSize::Small);
            let robot = RobotSpec::default();
            let mut pose = free_pose(&scene, &robot, start);
            for (v, w) in commands {
                let before = pose.position();
                let out = robot.step(&scene, &mut pose, v, w);
                prop_assert!(robot.fits(&scene, pose.position()));
                prop_assert!(out.moved <= robot.max_linear_step + 1e-5);
                // The straight segment swept by the step stays free too (no tunnelling).
                for k in 1..8 {
                    let t = k as f32 / 8.0;
                    let p = [before[0] + (pose.x - before[0]) * t, before[1] + (pose.z - before[1]) * t];
                    prop_assert!(scene.is_free(p, robot.radius - 5e-3, robot.height));
                }
            }
        }
    }
}
