//! Descriptor matching: mutual nearest neighbours by Hamming distance, with Lowe's ratio test and
//! an absolute distance cap (ORB-SLAM's TH_LOW-style bound) against matches that are merely the
//! least bad.

use crate::features::Descriptor;

/// Thresholds of [`mutual_matches`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchOptions {
    /// A match's distance must be below `ratio ×` the first descriptor's second-nearest distance
    /// (1: only a tie for nearest fails).
    pub ratio: f32,
    /// Largest Hamming distance accepted (of 256 bits).
    pub max_distance: u32,
}

impl Default for MatchOptions {
    fn default() -> Self {
        // The 3-D RANSAC downstream is the outlier filter (a wrong match almost never fits a
        // rigid pose within centimetres); on the simulator's frames a metre apart Lowe's 0.8 left
        // too few right matches to find the pose in 8 of 12 pairs, 0.95 in 2, 1.0 in 1, while pairs
        // seeing nothing in common stayed at most 7 chance inliers (docs/rgbd-matcher.md).
        Self {
            ratio: 1.0,
            max_distance: 80,
        }
    }
}

/// A descriptor match: indices into the first and second feature sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeatureMatch {
    pub first: usize,
    pub second: usize,
    pub distance: u32,
}

/// The pairs `(i, j)` where `second[j]` is `first[i]`'s nearest descriptor and `first[i]` is
/// `second[j]`'s, the distance is at most `max_distance`, and it is below `ratio` times the
/// distance from `first[i]` to its second-nearest in `second` (a tie for nearest fails). Ties for
/// nearest go to the lower index. Ordered by `i`.
///
/// Brute force: every distance is computed once and feeds both directions; at 500 × 500 that is
/// about a millisecond, less than a search structure would cost to build for 256-bit codes.
pub fn mutual_matches(
    first: &[Descriptor],
    second: &[Descriptor],
    options: &MatchOptions,
) -> Vec<FeatureMatch> {
    if first.is_empty() || second.is_empty() {
        return Vec::new();
    }
    // Per row: nearest column, its distance, second-nearest distance. Per column: nearest row.
    let mut row_best = vec![(0usize, u32::MAX, u32::MAX); first.len()];
    let mut col_best = vec![(0usize, u32::MAX); second.len()];
    for (i, a) in first.iter().enumerate() {
        let (mut best_j, mut best, mut next) = (0usize, u32::MAX, u32::MAX);
        for (j, (b, col)) in second.iter().zip(col_best.iter_mut()).enumerate() {
            let d = a.hamming(b);
            if d < best {
                next = best;
                best = d;
                best_j = j;
            } else if d < next {
                next = d;
            }
            if d < col.1 {
                *col = (i, d);
            }
        }
        row_best[i] = (best_j, best, next);
    }
    row_best
        .iter()
        .enumerate()
        .filter_map(|(i, &(j, d, next))| {
            let ratio_ok = next == u32::MAX || (d as f32) < options.ratio * next as f32;
            (col_best[j].0 == i && d <= options.max_distance && ratio_ok).then_some(FeatureMatch {
                first: i,
                second: j,
                distance: d,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The definition written out: sort each row's distances, look the column up separately.
    fn reference(first: &[Descriptor], second: &[Descriptor], options: &MatchOptions) -> Vec<FeatureMatch> {
        let mut out = Vec::new();
        for (i, a) in first.iter().enumerate() {
            let mut row: Vec<(u32, usize)> = second
                .iter()
                .enumerate()
                .map(|(j, b)| (a.hamming(b), j))
                .collect();
            row.sort();
            let Some(&(d, j)) = row.first() else { continue };
            let column_nearest = first
                .iter()
                .enumerate()
                .map(|(k, c)| (c.hamming(&second[j]), k))
                .min()
                .map(|(_, k)| k);
            let ratio_ok = row
                .get(1)
                .is_none_or(|&(next, _)| (d as f32) < options.ratio * next as f32);
            if column_nearest == Some(i) && d <= options.max_distance && ratio_ok {
                out.push(FeatureMatch {
                    first: i,
                    second: j,
                    distance: d,
                });
            }
        }
        out
    }

    /// Descriptors from a few bytes each (the rest zero), so that near neighbours and exact ties
    /// both happen often.
    fn descriptors(max: usize) -> impl Strategy<Value = Vec<Descriptor>> {
        proptest::collection::vec(proptest::array::uniform4(any::<u8>()), 0..max).prop_map(|v| {
            v.into_iter()
                .map(|b| {
                    let mut d = [0u8; 32];
                    d[0] = b[0];
                    d[7] = b[1];
                    d[19] = b[2] & 0x0f;
                    d[31] = b[3] & 0xf0;
                    Descriptor(d)
                })
                .collect()
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]
        #[test]
        fn agrees_with_the_brute_force_definition(
            first in descriptors(40),
            second in descriptors(40),
            ratio_percent in 50u32..=100,
            max_distance in 0u32..=24,
        ) {
            let options = MatchOptions { ratio: ratio_percent as f32 / 100.0, max_distance };
            prop_assert_eq!(mutual_matches(&first, &second, &options), reference(&first, &second, &options));
        }
    }

    #[test]
    fn ambiguous_and_distant_matches_are_refused() {
        let d = |byte: u8| {
            let mut x = [0u8; 32];
            x[0] = byte;
            Descriptor(x)
        };
        let options = MatchOptions {
            ratio: 0.8,
            max_distance: 2,
        };
        // Exact match, sole candidate.
        assert_eq!(mutual_matches(&[d(1)], &[d(1)], &options).len(), 1);
        // Two equally near candidates: the ratio test fails.
        assert!(mutual_matches(&[d(0)], &[d(1), d(2)], &options).is_empty());
        // Nearest but too far.
        assert!(mutual_matches(&[d(0)], &[d(0b111)], &options).is_empty());
        assert!(mutual_matches(&[], &[d(0)], &options).is_empty());
    }
}
