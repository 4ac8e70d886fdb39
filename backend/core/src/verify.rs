//! Geometric verification of correspondences: the matches between two views must agree with one
//! similarity transform (rotation, translation and scale) between the views' own pointmaps.
//!
//! Why: a correspondence is a zero-cost link, and a dense costmap takes the least cost over its
//! matched pixels (Eq. 5), so one wrong match onto a low-cost region (the goal object, say) gives
//! every query pixel near it a cost close to zero. Matchers make such mistakes (the simulator's
//! `mast3r-like` preset replaces 5 % of its matches by random pixels, as a reference for what
//! MASt3R gets wrong); a wrong match's two 3D points almost never fit the transform the rest of the
//! matches agree on, while a right one does up to depth noise.
//!
//! Method: RANSAC over three-match samples (Horn's closed-form similarity fit, solved through the
//! 4 × 4 symmetric eigenproblem, nalgebra's `SymmetricEigen`), a match is an inlier when its residual is
//! within `max_error + relative_error · depth`; the best sample's inliers are refitted once and
//! re-tested. Deterministic: the samples come from a fixed-seed generator. Where no transform is
//! supported by enough matches (too few, or a degenerate view), every match is kept.

use nalgebra::{Matrix3, Matrix4, Quaternion, SymmetricEigen, UnitQuaternion, Vector3};

use crate::geometry::{Pixel, Point3, Pointmap};
use crate::rng::SplitMix64;

/// Thresholds of [`verify_matches`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerifyOptions {
    /// RANSAC samples drawn.
    pub iterations: usize,
    /// A match is an inlier when its residual (metres, in the first view's frame) is within
    /// `max_error + relative_error · depth` (depth: the point's distance from the first camera).
    pub max_error: f32,
    pub relative_error: f32,
    /// Below this many matches with valid points, or this many inliers of the best transform,
    /// nothing is dropped.
    pub min_inliers: usize,
    /// The best transform must explain at least this fraction of the matches with valid points,
    /// else nothing is dropped.
    pub min_inlier_share: f32,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            iterations: 64,
            max_error: 0.1,
            relative_error: 0.05,
            min_inliers: 8,
            min_inlier_share: 0.3,
        }
    }
}

/// A similarity transform `b ≈ scale · R · a + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    pub rotation: [[f32; 3]; 3],
    pub translation: Point3,
    pub scale: f32,
}

impl Similarity {
    pub fn apply(&self, p: Point3) -> Point3 {
        let r = &self.rotation;
        std::array::from_fn(|i| {
            self.scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]) + self.translation[i]
        })
    }

    /// The least-squares similarity taking each `pairs[k].0` onto `pairs[k].1` (Horn 1987, unit
    /// quaternions); `None` for fewer than three pairs or points that do not span a plane.
    pub fn fit(pairs: &[(Point3, Point3)]) -> Option<Similarity> {
        if pairs.len() < 3 {
            return None;
        }
        let n = pairs.len() as f64;
        let point = |p: &Point3| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let mut ca = Vector3::zeros();
        let mut cb = Vector3::zeros();
        for (a, b) in pairs {
            ca += point(a) / n;
            cb += point(b) / n;
        }
        // Cross-covariance s = Σ a' b'ᵀ and the spreads of both sets.
        let mut s = Matrix3::<f64>::zeros();
        let (mut spread_a, mut spread_b) = (0f64, 0f64);
        for (a, b) in pairs {
            let (da, db) = (point(a) - ca, point(b) - cb);
            s += da * db.transpose();
            spread_a += da.norm_squared();
            spread_b += db.norm_squared();
        }
        if spread_a < 1e-12 || spread_b < 1e-12 {
            return None;
        }
        let (sxx, sxy, sxz) = (s[(0, 0)], s[(0, 1)], s[(0, 2)]);
        let (syx, syy, syz) = (s[(1, 0)], s[(1, 1)], s[(1, 2)]);
        let (szx, szy, szz) = (s[(2, 0)], s[(2, 1)], s[(2, 2)]);
        #[rustfmt::skip]
        let horn = Matrix4::new(
            sxx + syy + szz, syz - szy,       szx - sxz,        sxy - syx,
            syz - szy,       sxx - syy - szz, sxy + syx,        szx + sxz,
            szx - sxz,       sxy + syx,       -sxx + syy - szz, syz + szy,
            sxy - syx,       szx + sxz,       syz + szy,        -sxx - syy + szz,
        );
        let eigen = SymmetricEigen::new(horn);
        let mut order = [0usize, 1, 2, 3];
        order.sort_by(|&i, &j| eigen.eigenvalues[j].total_cmp(&eigen.eigenvalues[i]));
        let (largest, second) = (eigen.eigenvalues[order[0]], eigen.eigenvalues[order[1]]);
        // Collinear or coincident points leave the rotation undetermined: the two largest
        // eigenvalues (nearly) tie.
        if largest - second <= 1e-9 * largest.abs().max(1e-12) {
            return None;
        }
        let q = eigen.eigenvectors.column(order[0]);
        let rotation =
            UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3])).to_rotation_matrix();
        // Scale: Σ b'·(R a') / Σ |a'|² (the least-squares scale for that rotation).
        let dot: f64 = pairs
            .iter()
            .map(|(a, b)| (point(b) - cb).dot(&(rotation * (point(a) - ca))))
            .sum();
        let scale = dot / spread_a;
        if !scale.is_finite() || scale <= 0.0 {
            return None;
        }
        let translation = cb - scale * (rotation * ca);
        let r = rotation.matrix();
        Some(Similarity {
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32)),
            translation: std::array::from_fn(|i| translation[i] as f32),
            scale: scale as f32,
        })
    }
}

/// Which of `matches` (pixel in view a, pixel in view b) agree with one similarity transform between
/// the views' pointmaps (see the module notes). Matches whose pixels have no valid point are kept:
/// verification has nothing to say about them, and what uses the matches drops them anyway.
pub fn verify_matches(
    a: &Pointmap,
    b: &Pointmap,
    matches: &[(Pixel, Pixel)],
    options: &VerifyOptions,
) -> Vec<bool> {
    let mut keep = vec![true; matches.len()];
    // (index, point in b, point in a): the transform takes b's points into a's frame.
    let valid: Vec<(usize, Point3, Point3)> = matches
        .iter()
        .enumerate()
        .filter_map(|(k, (pa, pb))| Some((k, b.get(*pb)?, a.get(*pa)?)))
        .collect();
    if valid.len() < options.min_inliers.max(3) {
        return keep;
    }
    let inliers_of = |t: &Similarity| -> Vec<bool> {
        valid
            .iter()
            .map(|(_, from, to)| {
                let p = t.apply(*from);
                let error = ((p[0] - to[0]).powi(2) + (p[1] - to[1]).powi(2) + (p[2] - to[2]).powi(2)).sqrt();
                let depth = (to[0] * to[0] + to[1] * to[1] + to[2] * to[2]).sqrt();
                error <= options.max_error + options.relative_error * depth
            })
            .collect()
    };
    let mut rng = SplitMix64::new(0x005E_ED0F_7E57 ^ valid.len() as u64);
    let mut best: Option<(usize, Vec<bool>)> = None;
    for _ in 0..options.iterations {
        let i = rng.below(valid.len());
        let j = rng.below(valid.len());
        let k = rng.below(valid.len());
        if i == j || j == k || i == k {
            continue;
        }
        let sample = [valid[i], valid[j], valid[k]].map(|(_, from, to)| (from, to));
        let Some(t) = Similarity::fit(&sample) else {
            continue;
        };
        let inliers = inliers_of(&t);
        let count = inliers.iter().filter(|&&x| x).count();
        if best.as_ref().is_none_or(|(c, _)| count > *c) {
            best = Some((count, inliers));
        }
    }
    let Some((_, inliers)) = best else {
        return keep;
    };
    // Refit on the sample's inliers, and test again against that transform.
    let support: Vec<(Point3, Point3)> = valid
        .iter()
        .zip(&inliers)
        .filter(|&(_, &inlier)| inlier)
        .map(|((_, from, to), _)| (*from, *to))
        .collect();
    let inliers = Similarity::fit(&support).map_or(inliers, |t| inliers_of(&t));
    let count = inliers.iter().filter(|&&x| x).count();
    if count < options.min_inliers || (count as f32) < options.min_inlier_share * valid.len() as f32 {
        return keep;
    }
    for ((k, _, _), inlier) in valid.iter().zip(inliers) {
        keep[*k] = inlier;
    }
    keep
}

/// Drops from `matches` those [`verify_matches`] rejects (keeping their order); returns how many
/// were dropped.
pub fn retain_verified(
    a: &Pointmap,
    b: &Pointmap,
    matches: &mut Vec<(Pixel, Pixel)>,
    options: &VerifyOptions,
) -> usize {
    let keep = verify_matches(a, b, matches, options);
    let before = matches.len();
    let mut kept = keep.iter();
    matches.retain(|_| kept.next().copied().unwrap_or(true));
    before - matches.len()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::ImageSize;

    /// The fit as it was before nalgebra (cyclic Jacobi rotations, the rotation from the
    /// quaternion written out): the reference the nalgebra fit is held to.
    fn reference_fit(pairs: &[(Point3, Point3)]) -> Option<Similarity> {
        if pairs.len() < 3 {
            return None;
        }
        let n = pairs.len() as f64;
        let mut ca = [0f64; 3];
        let mut cb = [0f64; 3];
        for (a, b) in pairs {
            for i in 0..3 {
                ca[i] += f64::from(a[i]) / n;
                cb[i] += f64::from(b[i]) / n;
            }
        }
        // Cross-covariance s[i][j] = Σ a'_i b'_j and the spreads of both sets.
        let mut s = [[0f64; 3]; 3];
        let (mut spread_a, mut spread_b) = (0f64, 0f64);
        for (a, b) in pairs {
            let da: [f64; 3] = std::array::from_fn(|i| f64::from(a[i]) - ca[i]);
            let db: [f64; 3] = std::array::from_fn(|i| f64::from(b[i]) - cb[i]);
            for i in 0..3 {
                for j in 0..3 {
                    s[i][j] += da[i] * db[j];
                }
            }
            spread_a += da.iter().map(|v| v * v).sum::<f64>();
            spread_b += db.iter().map(|v| v * v).sum::<f64>();
        }
        if spread_a < 1e-12 || spread_b < 1e-12 {
            return None;
        }
        let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = s;
        let horn = [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ];
        let (values, vectors) = reference_eigen4(horn);
        let mut order = [0usize, 1, 2, 3];
        order.sort_by(|&i, &j| values[j].total_cmp(&values[i]));
        // Collinear or coincident points leave the rotation undetermined: the two largest
        // eigenvalues (nearly) tie.
        if values[order[0]] - values[order[1]] <= 1e-9 * values[order[0]].abs().max(1e-12) {
            return None;
        }
        let q: [f64; 4] = std::array::from_fn(|k| vectors[k][order[0]]);
        let [w, x, y, z] = q;
        let rotation64 = [
            [
                w * w + x * x - y * y - z * z,
                2.0 * (x * y - w * z),
                2.0 * (x * z + w * y),
            ],
            [
                2.0 * (x * y + w * z),
                w * w - x * x + y * y - z * z,
                2.0 * (y * z - w * x),
            ],
            [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                w * w - x * x - y * y + z * z,
            ],
        ];
        // Scale: Σ b'·(R a') / Σ |a'|² (the least-squares scale for that rotation).
        let mut dot = 0f64;
        for (a, b) in pairs {
            let da: [f64; 3] = std::array::from_fn(|i| f64::from(a[i]) - ca[i]);
            for i in 0..3 {
                let ra = rotation64[i][0] * da[0] + rotation64[i][1] * da[1] + rotation64[i][2] * da[2];
                dot += (f64::from(b[i]) - cb[i]) * ra;
            }
        }
        let scale = dot / spread_a;
        if !scale.is_finite() || scale <= 0.0 {
            return None;
        }
        let translation: [f64; 3] = std::array::from_fn(|i| {
            cb[i] - scale * (rotation64[i][0] * ca[0] + rotation64[i][1] * ca[1] + rotation64[i][2] * ca[2])
        });
        Some(Similarity {
            rotation: rotation64.map(|row| row.map(|v| v as f32)),
            translation: translation.map(|v| v as f32),
            scale: scale as f32,
        })
    }

    /// Eigenvalues and eigenvectors (columns) of a symmetric 4 × 4 matrix, by cyclic Jacobi rotations.
    fn reference_eigen4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
        let mut v = [[0f64; 4]; 4];
        for (i, row) in v.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        for _sweep in 0..50 {
            let off: f64 = (0..4)
                .flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j)))
                .map(|(i, j)| a[i][j] * a[i][j])
                .sum();
            let scale: f64 = (0..4).map(|i| a[i][i] * a[i][i]).sum::<f64>() + off;
            if off <= 1e-30 * scale.max(1e-300) {
                break;
            }
            for p in 0..3 {
                for q in p + 1..4 {
                    if a[p][q].abs() < 1e-300 {
                        continue;
                    }
                    let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                    let sign = if theta >= 0.0 { 1.0 } else { -1.0 };
                    let t = sign / (theta.abs() + (theta * theta + 1.0).sqrt());
                    let c = 1.0 / (t * t + 1.0).sqrt();
                    let s = t * c;
                    for k in 0..4 {
                        let (akp, akq) = (a[k][p], a[k][q]);
                        a[k][p] = c * akp - s * akq;
                        a[k][q] = s * akp + c * akq;
                    }
                    for k in 0..4 {
                        let (apk, aqk) = (a[p][k], a[q][k]);
                        a[p][k] = c * apk - s * aqk;
                        a[q][k] = s * apk + c * aqk;
                    }
                    for row in v.iter_mut() {
                        let (vp, vq) = (row[p], row[q]);
                        row[p] = c * vp - s * vq;
                        row[q] = s * vp + c * vq;
                    }
                }
            }
        }
        ([a[0][0], a[1][1], a[2][2], a[3][3]], v)
    }

    /// Thousandths in `range`, as f32: proptest's own f32 range sampler can trip its debug
    /// assertion on some seeds (proptest-rs float_samplers), integers cannot.
    fn milli(range: std::ops::Range<i32>) -> impl proptest::strategy::Strategy<Value = f32> {
        proptest::strategy::Strategy::prop_map(range, |v| v as f32 / 1000.0)
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(300))]
        #[test]
        fn the_fit_agrees_with_the_jacobi_reference(
            points in proptest::collection::vec(proptest::array::uniform3(milli(-5000..5000)), 3..40),
            angle in milli(-3100..3100),
            axis in proptest::array::uniform3(milli(-1000..1000)),
            scale in milli(200..5000),
            shift in proptest::array::uniform3(milli(-3000..3000)),
            noise in milli(0..50),
        ) {
            // b = scale · R(axis, angle) · a + shift, plus a little deterministic noise.
            let norm = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt().max(1e-3);
            let k = axis.map(|v| v / norm);
            let (s, c) = angle.sin_cos();
            let rotate = |p: Point3| -> Point3 {
                let kxp = [k[1] * p[2] - k[2] * p[1], k[2] * p[0] - k[0] * p[2], k[0] * p[1] - k[1] * p[0]];
                let kdp = k[0] * p[0] + k[1] * p[1] + k[2] * p[2];
                std::array::from_fn(|i| p[i] * c + kxp[i] * s + k[i] * kdp * (1.0 - c))
            };
            let pairs: Vec<(Point3, Point3)> = points
                .iter()
                .enumerate()
                .map(|(n, &a)| {
                    let r = rotate(a);
                    let wobble = noise * ((n as f32 * 1.7).sin());
                    (a, std::array::from_fn(|i| scale * r[i] + shift[i] + wobble))
                })
                .collect();
            let (got, want) = (Similarity::fit(&pairs), reference_fit(&pairs));
            proptest::prop_assert_eq!(got.is_some(), want.is_some());
            if let (Some(g), Some(w)) = (got, want) {
                // Both solve the same least-squares problem in f64 and round to f32.
                proptest::prop_assert!((g.scale - w.scale).abs() <= 1e-5 * w.scale.max(1.0), "{g:?} vs {w:?}");
                for i in 0..3 {
                    proptest::prop_assert!((g.translation[i] - w.translation[i]).abs() <= 1e-4, "{g:?} vs {w:?}");
                    for j in 0..3 {
                        proptest::prop_assert!((g.rotation[i][j] - w.rotation[i][j]).abs() <= 1e-5, "{g:?} vs {w:?}");
                    }
                }
            }
        }
    }

    fn rotation_about_y(angle: f32) -> [[f32; 3]; 3] {
        let (s, c) = angle.sin_cos();
        [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    }

    #[test]
    fn fit_recovers_a_similarity() {
        let truth = Similarity {
            rotation: rotation_about_y(0.4),
            translation: [0.3, -0.1, 0.7],
            scale: 1.08,
        };
        let points: Vec<Point3> = (0..20)
            .map(|i| {
                let f = i as f32;
                [
                    (f * 0.37).sin() * 2.0,
                    (f * 0.11).cos(),
                    1.0 + (f * 0.53).cos().abs() * 4.0,
                ]
            })
            .collect();
        let pairs: Vec<(Point3, Point3)> = points.iter().map(|&p| (p, truth.apply(p))).collect();
        let fit = Similarity::fit(&pairs).expect("a fit");
        assert!((fit.scale - truth.scale).abs() < 1e-4, "{fit:?}");
        for p in &points {
            let (a, b) = (fit.apply(*p), truth.apply(*p));
            for i in 0..3 {
                assert!((a[i] - b[i]).abs() < 1e-4, "{a:?} vs {b:?}");
            }
        }
        // Three collinear points do not fix a rotation.
        let line: Vec<(Point3, Point3)> = (0..3)
            .map(|i| ([i as f32, 0.0, 1.0], [i as f32, 0.0, 1.0]))
            .collect();
        assert!(Similarity::fit(&line).is_none());
    }

    /// Two views of one random scene a similarity apart, matched pixel for pixel, with a share of
    /// the matches pointed at random pixels: verification drops (nearly) exactly those.
    #[test]
    fn wrong_matches_are_dropped_and_right_ones_kept() {
        let size = ImageSize::new(40, 30);
        let mut rng = SplitMix64::new(3);
        let points_a: Vec<Point3> = (0..size.pixel_count())
            .map(|_| {
                [
                    rng.unit() * 4.0 - 2.0,
                    rng.unit() * 2.0 - 1.0,
                    1.0 + rng.unit() * 5.0,
                ]
            })
            .collect();
        let transform = Similarity {
            rotation: rotation_about_y(-0.3),
            translation: [0.5, 0.0, -0.4],
            scale: 0.95,
        };
        // View b's pixel k sees the point of a's pixel k, in b's frame (a = T(b)).
        let inverse_points: Vec<Point3> = points_a
            .iter()
            .map(|p| {
                let d: [f32; 3] =
                    std::array::from_fn(|i| (p[i] - transform.translation[i]) / transform.scale);
                let r = &transform.rotation;
                std::array::from_fn(|i| r[0][i] * d[0] + r[1][i] * d[1] + r[2][i] * d[2])
            })
            .collect();
        let a = Pointmap::new(size, points_a).expect("pointmap");
        let b = Pointmap::new(size, inverse_points).expect("pointmap");
        let mut wrong = Vec::new();
        let matches: Vec<(Pixel, Pixel)> = (0..300)
            .map(|k| {
                let p = Pixel::new(rng.below(40) as u32, rng.below(30) as u32);
                if k % 10 == 0 {
                    wrong.push(k);
                    (p, Pixel::new(rng.below(40) as u32, rng.below(30) as u32))
                } else {
                    (p, p)
                }
            })
            .collect();
        let keep = verify_matches(&a, &b, &matches, &VerifyOptions::default());
        let right_dropped = (0..300).filter(|k| !wrong.contains(k) && !keep[*k]).count();
        let wrong_kept = wrong.iter().filter(|&&k| keep[k]).count();
        assert_eq!(right_dropped, 0);
        // A random pixel can land on a point close to the right one; rarely.
        assert!(
            wrong_kept <= 2,
            "{wrong_kept} of {} wrong matches kept",
            wrong.len()
        );
        // Too few matches: nothing is judged.
        assert!(
            verify_matches(&a, &b, &matches[..5], &VerifyOptions::default())
                .iter()
                .all(|&k| k)
        );
    }
}
