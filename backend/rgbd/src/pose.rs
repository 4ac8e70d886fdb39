//! The relative rigid pose of two RGB-D views from 3-D point pairs: Horn's closed form (through
//! `mnav_core::verify::Similarity::fit`) inside a RANSAC over three-pair samples. Depth is metric in
//! both views, so the transform is rigid: the scale Horn's fit would add is left out.

use mnav_core::rng::SplitMix64;
use mnav_core::verify::Similarity;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The same surface point in the first and in the second camera's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointPair {
    pub first: Point3<f32>,
    pub second: Point3<f32>,
}

/// The least-squares rigid transform `T` with `second ≈ T · first`; `None` for fewer than three
/// pairs or points that do not span a plane.
pub fn fit_rigid(pairs: &[PointPair]) -> Option<Isometry3<f32>> {
    // Horn's rotation maximises Σ b'·R a' whatever the scale, so the similarity's rotation is the
    // rigid one; only the translation is recomputed with scale 1.
    let as_arrays: Vec<([f32; 3], [f32; 3])> = pairs
        .iter()
        .map(|p| (p.first.coords.into(), p.second.coords.into()))
        .collect();
    let similarity = Similarity::fit(&as_arrays)?;
    let r = similarity.rotation;
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::new(
        r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
    ));
    let n = pairs.len() as f64;
    let mean = |f: &dyn Fn(&PointPair) -> Point3<f32>| -> Vector3<f64> {
        pairs
            .iter()
            .map(|p| f(p).coords.cast::<f64>())
            .sum::<Vector3<f64>>()
            / n
    };
    let (ca, cb) = (mean(&|p| p.first), mean(&|p| p.second));
    let translation = cb - rotation.cast::<f64>() * ca;
    Some(Isometry3::from_parts(
        Translation3::from(translation.cast::<f32>()),
        UnitQuaternion::from_rotation_matrix(&rotation),
    ))
}

/// Settings of [`estimate_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacOptions {
    /// Most samples drawn; fewer when the inlier share found so far makes more pointless.
    pub max_iterations: usize,
    /// A pair is an inlier when `|T·first − second| ≤ max_error + relative_error · first.z`
    /// (metres): keypoints are located to a pixel or so, which grows with depth.
    pub max_error: f32,
    pub relative_error: f32,
    /// Fewer inliers than this and no pose is reported: the views do not (reliably) overlap.
    /// Chance poses between views with nothing in common explained at most 7 in our measurements.
    pub min_inliers: usize,
    /// Confidence that one all-inlier sample was drawn, for stopping early.
    pub confidence: f64,
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            max_iterations: 300,
            max_error: 0.03,
            relative_error: 0.03,
            min_inliers: 10,
            confidence: 0.999,
            seed: 0x005E_ED0F_2B6D,
        }
    }
}

/// A relative pose with the pairs that support it.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
    /// Takes points of the first camera's frame into the second's.
    pub second_from_first: Isometry3<f32>,
    /// Indices of the inlier pairs, ascending.
    pub inliers: Vec<usize>,
}

fn is_inlier(t: &Isometry3<f32>, pair: &PointPair, options: &RansacOptions) -> bool {
    (t * pair.first - pair.second).norm() <= options.max_error + options.relative_error * pair.first.z
}

fn inliers_of(t: &Isometry3<f32>, pairs: &[PointPair], options: &RansacOptions) -> Vec<usize> {
    (0..pairs.len())
        .filter(|&k| is_inlier(t, &pairs[k], options))
        .collect()
}

/// The rigid transform most pairs agree with (RANSAC, then a refit on the inliers, re-tested), or
/// `None` when fewer than `min_inliers` agree. Deterministic for a seed.
pub fn estimate_pose(pairs: &[PointPair], options: &RansacOptions) -> Option<PoseEstimate> {
    let n = pairs.len();
    if n < options.min_inliers.max(3) {
        return None;
    }
    let mut rng = SplitMix64::new(options.seed ^ (n as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut best: Option<(Isometry3<f32>, usize)> = None;
    let mut needed = options.max_iterations;
    let mut drawn = 0;
    while drawn < needed {
        drawn += 1;
        let (i, j, k) = (rng.below(n), rng.below(n), rng.below(n));
        if i == j || j == k || i == k {
            continue;
        }
        let Some(t) = fit_rigid(&[pairs[i], pairs[j], pairs[k]]) else {
            continue;
        };
        let count = pairs.iter().filter(|p| is_inlier(&t, p, options)).count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((t, count));
            // Samples needed for `confidence` of one all-inlier draw at this inlier share.
            let share = count as f64 / n as f64;
            let all_inlier = share.powi(3).clamp(1e-12, 1.0 - 1e-12);
            let bound = ((1.0 - options.confidence).ln() / (1.0 - all_inlier).ln()).ceil();
            needed = needed.min(bound.max(1.0) as usize);
        }
    }
    let (t, _) = best?;
    let inliers = inliers_of(&t, pairs, options);
    let support: Vec<PointPair> = inliers.iter().map(|&k| pairs[k]).collect();
    let refit = fit_rigid(&support).unwrap_or(t);
    let refit_inliers = inliers_of(&refit, pairs, options);
    let (t, inliers) = if refit_inliers.len() >= inliers.len() {
        (refit, refit_inliers)
    } else {
        (t, inliers)
    };
    (inliers.len() >= options.min_inliers).then_some(PoseEstimate {
        second_from_first: t,
        inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth() -> Isometry3<f32> {
        Isometry3::new(Vector3::new(0.3, -0.05, 0.8), Vector3::new(0.02, 0.4, -0.01))
    }

    fn scene(count: usize) -> Vec<Point3<f32>> {
        (0..count)
            .map(|i| {
                let f = i as f32;
                Point3::new(
                    (f * 0.37).sin() * 2.0,
                    (f * 0.11).cos() * 0.8,
                    1.0 + (f * 0.53).cos().abs() * 4.0,
                )
            })
            .collect()
    }

    fn close(a: &Isometry3<f32>, b: &Isometry3<f32>, tolerance: f32) -> bool {
        let d = a.inverse() * b;
        d.translation.vector.norm() < tolerance && d.rotation.angle() < tolerance
    }

    #[test]
    fn fit_is_rigid_even_when_the_points_disagree_on_scale() {
        let t = truth();
        let pairs: Vec<PointPair> = scene(30)
            .into_iter()
            .map(|p| PointPair {
                first: p,
                second: t * p,
            })
            .collect();
        let fit = fit_rigid(&pairs).unwrap();
        assert!(close(&fit, &t, 1e-4), "{fit:?}");
        // Scaled second points: a similarity would absorb the scale, the rigid fit keeps 1.
        let scaled: Vec<PointPair> = pairs
            .iter()
            .map(|p| PointPair {
                second: Point3::from(p.second.coords * 1.1),
                ..*p
            })
            .collect();
        let fit = fit_rigid(&scaled).unwrap();
        assert!((fit.rotation.angle() - t.rotation.angle()).abs() < 0.05);
        assert!(fit_rigid(&pairs[..2]).is_none());
    }

    #[test]
    fn ransac_finds_the_pose_among_outliers() {
        let t = truth();
        let mut rng = SplitMix64::new(5);
        let points = scene(80);
        let pairs: Vec<PointPair> = points
            .iter()
            .enumerate()
            .map(|(k, &p)| {
                let second = if k % 3 == 0 {
                    Point3::new(rng.unit() * 4.0 - 2.0, rng.unit() - 0.5, 1.0 + rng.unit() * 5.0)
                } else {
                    t * p
                };
                PointPair { first: p, second }
            })
            .collect();
        let estimate = estimate_pose(&pairs, &RansacOptions::default()).unwrap();
        assert!(close(&estimate.second_from_first, &t, 1e-3));
        let right: Vec<usize> = (0..80).filter(|k| k % 3 != 0).collect();
        // Every right pair is an inlier; a random one rarely lands near the truth.
        assert!(right.iter().all(|k| estimate.inliers.contains(k)));
        assert!(estimate.inliers.len() <= right.len() + 2);
        assert_eq!(Some(estimate), estimate_pose(&pairs, &RansacOptions::default()));
    }

    #[test]
    fn random_pairs_give_no_pose() {
        let mut rng = SplitMix64::new(9);
        let mut point = || Point3::new(rng.unit() * 6.0 - 3.0, rng.unit() - 0.5, 0.5 + rng.unit() * 6.0);
        let pairs: Vec<PointPair> = (0..60)
            .map(|_| PointPair {
                first: point(),
                second: point(),
            })
            .collect();
        assert!(estimate_pose(&pairs, &RansacOptions::default()).is_none());
        assert!(estimate_pose(&pairs[..5], &RansacOptions::default()).is_none());
    }
}
