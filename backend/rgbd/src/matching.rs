//! Descriptor matching: mutual nearest neighbours by Hamming distance, with Lowe's ratio test and
//! an absolute distance cap (ORB-SLAM's TH_LOW-style bound) against matches that are merely the
//! least bad.

use crate::features::{Descriptor, hamming_words};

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
/// Brute force: every distance is computed once and feeds both directions; at 1,000 × 1,000 (the
/// default keypoint count) that is about 2 ms on one core here, less than a search structure
/// would cost to build for 256-bit codes.
pub fn mutual_matches(
    first: &[Descriptor],
    second: &[Descriptor],
    options: &MatchOptions,
) -> Vec<FeatureMatch> {
    mutual_matches_where(first, second, options, |_, _| true)
}

/// [`mutual_matches`] among the pairs near where a guessed pose puts them: `first[i]` may match
/// `second[j]` only when `predicted[i]` (its position in the second image under the guess) lies
/// within `radius` pixels of `positions[j]`. Nearest, second-nearest and mutuality are all taken
/// among those pairs, so a texture that repeats across the image no longer competes.
pub fn guided_matches(
    first: &[Descriptor],
    predicted: &[Option<[f32; 2]>],
    second: &[Descriptor],
    positions: &[[f32; 2]],
    radius: f32,
    options: &MatchOptions,
) -> Vec<FeatureMatch> {
    let r2 = radius * radius;
    mutual_matches_where(first, second, options, |i, j| {
        match (predicted.get(i).copied().flatten(), positions.get(j)) {
            (Some([u, v]), Some([x, y])) => (u - x).powi(2) + (v - y).powi(2) <= r2,
            _ => false,
        }
    })
}

fn mutual_matches_where(
    first: &[Descriptor],
    second: &[Descriptor],
    options: &MatchOptions,
    allowed: impl Fn(usize, usize) -> bool,
) -> Vec<FeatureMatch> {
    if first.is_empty() || second.is_empty() {
        return Vec::new();
    }
    let (row_best, col_best) = mnav_core::simd::SimdPath::current().dispatch(NearestBoth {
        first: &words(first),
        second: &words(second),
        allowed,
    });
    row_best
        .iter()
        .enumerate()
        .filter(|&(_, &(_, d, _))| d != u32::MAX)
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

fn words(descriptors: &[Descriptor]) -> Vec<[u64; 4]> {
    descriptors.iter().map(Descriptor::words).collect()
}

/// Per row: nearest column, its distance, second-nearest distance; per column: nearest row and
/// its distance. Every distance is computed once and feeds both directions.
struct NearestBoth<'a, F> {
    first: &'a [[u64; 4]],
    second: &'a [[u64; 4]],
    allowed: F,
}

type RowBest = (usize, u32, u32);
type ColBest = (usize, u32);

/// Bits of a key below the distance: a distance and an index share one `u32` (distance above,
/// index below), so that one unsigned minimum finds the nearest and breaks ties by the lower
/// index, and every pass is a vector minimum.
const INDEX_BITS: u32 = 22;
const INDEX_MASK: u32 = (1 << INDEX_BITS) - 1;
/// The key's distance for a pair not allowed: above any of 256 bits, below the initial `MAX`.
const NOT_ALLOWED: u32 = 512;
/// Feature lists longer than this (never from one image) take the plain scalar loop.
const MAX_KEYED: usize = 1 << INDEX_BITS;

fn key_distance(key: u32) -> u32 {
    match key >> INDEX_BITS {
        d if d >= NOT_ALLOWED => u32::MAX,
        d => d,
    }
}

impl<F: Fn(usize, usize) -> bool> pulp::WithSimd for NearestBoth<'_, F> {
    type Output = (Vec<RowBest>, Vec<ColBest>);

    // Compiled for the widest instruction set (through pulp): the baseline x86-64 build has no
    // `popcnt`, and a software population count with a branchy scan made this loop a third of the
    // RGB-D navigation loop's time.
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> Self::Output {
        if self.first.len() > MAX_KEYED || self.second.len() > MAX_KEYED {
            return self.scalar();
        }
        let mut row_best = Vec::with_capacity(self.first.len());
        let mut col_keys = vec![u32::MAX; self.second.len()];
        let mut row = vec![0u32; self.second.len()];
        for (i, a) in self.first.iter().enumerate() {
            for (j, (key, b)) in row.iter_mut().zip(self.second).enumerate() {
                let d = if (self.allowed)(i, j) {
                    hamming_words(a, b)
                } else {
                    NOT_ALLOWED
                };
                *key = (d << INDEX_BITS) | j as u32;
            }
            let best = row.iter().copied().fold(u32::MAX, u32::min);
            let next = row
                .iter()
                .map(|&k| if k == best { u32::MAX } else { k })
                .fold(u32::MAX, u32::min);
            let next = if next == u32::MAX {
                u32::MAX
            } else {
                key_distance(next)
            };
            row_best.push(match key_distance(best) {
                u32::MAX => (0, u32::MAX, u32::MAX),
                d => ((best & INDEX_MASK) as usize, d, next),
            });
            let i = (i as u32) & INDEX_MASK;
            for (&key, col) in row.iter().zip(&mut col_keys) {
                *col = (*col).min((key & !INDEX_MASK) | i);
            }
        }
        let col_best = col_keys
            .into_iter()
            .map(|k| match key_distance(k) {
                u32::MAX => (0, u32::MAX),
                d => ((k & INDEX_MASK) as usize, d),
            })
            .collect();
        (row_best, col_best)
    }
}

impl<F: Fn(usize, usize) -> bool> NearestBoth<'_, F> {
    fn scalar(self) -> (Vec<RowBest>, Vec<ColBest>) {
        let mut row_best = vec![(0usize, u32::MAX, u32::MAX); self.first.len()];
        let mut col_best = vec![(0usize, u32::MAX); self.second.len()];
        for (i, a) in self.first.iter().enumerate() {
            let (mut best_j, mut best, mut next) = (0usize, u32::MAX, u32::MAX);
            for (j, (b, col)) in self.second.iter().zip(col_best.iter_mut()).enumerate() {
                if !(self.allowed)(i, j) {
                    continue;
                }
                let d = hamming_words(a, b);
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
        (row_best, col_best)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The definition written out: sort each row's distances, look the column up separately.
    /// Only pairs `allowed(i, j)` take part.
    fn reference(
        first: &[Descriptor],
        second: &[Descriptor],
        options: &MatchOptions,
        allowed: &dyn Fn(usize, usize) -> bool,
    ) -> Vec<FeatureMatch> {
        let mut out = Vec::new();
        for (i, a) in first.iter().enumerate() {
            let mut row: Vec<(u32, usize)> = second
                .iter()
                .enumerate()
                .filter(|&(j, _)| allowed(i, j))
                .map(|(j, b)| (a.hamming(b), j))
                .collect();
            row.sort();
            let Some(&(d, j)) = row.first() else { continue };
            let column_nearest = first
                .iter()
                .enumerate()
                .filter(|&(k, _)| allowed(k, j))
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
            prop_assert_eq!(mutual_matches(&first, &second, &options), reference(&first, &second, &options, &|_, _| true));
        }

        #[test]
        fn guided_matching_is_the_definition_among_pairs_near_their_prediction(
            first in descriptors(40),
            second in descriptors(40),
            predicted in proptest::collection::vec(proptest::option::weighted(0.8, (0u8..8, 0u8..8)), 40),
            positions in proptest::collection::vec((0u8..8, 0u8..8), 40),
            radius in 0u8..4,
        ) {
            let options = MatchOptions { ratio: 0.9, max_distance: 20 };
            let predicted: Vec<Option<[f32; 2]>> =
                predicted.iter().map(|p| p.map(|(u, v)| [f32::from(u), f32::from(v)])).collect();
            let positions: Vec<[f32; 2]> = positions.iter().map(|&(u, v)| [f32::from(u), f32::from(v)]).collect();
            let r = f32::from(radius);
            let near = |i: usize, j: usize| match (predicted[i], positions[j]) {
                (Some(p), q) => (p[0] - q[0]).hypot(p[1] - q[1]) <= r,
                (None, _) => false,
            };
            prop_assert_eq!(
                guided_matches(&first, &predicted[..first.len()], &second, &positions[..second.len()], r, &options),
                reference(&first, &second, &options, &near)
            );
        }
    }

    proptest! {
        #[test]
        fn the_scalar_loop_for_long_lists_finds_what_the_keyed_one_does(
            first in descriptors(40),
            second in descriptors(40),
            modulus in 1usize..4,
        ) {
            let (first, second) = (words(&first), words(&second));
            let both = || NearestBoth { first: &first, second: &second, allowed: |i: usize, j: usize| (i + j).is_multiple_of(modulus) };
            for path in mnav_core::simd::SimdPath::available() {
                prop_assert_eq!(both().scalar(), path.dispatch(both()), "{:?}", path);
            }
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
