//! Bridging costs, reference-frame choice and the dense WayPixel costmap (paper Eqs. 3–5).
//!
//! All three are one operation: for query points `u` and sources `m` with known costs `c_m`,
//! `cost(u) = min_m (‖u − m‖ + c_m)`. This module holds the costmap types ([`WayPixelCostmap`],
//! [`CostSources`], [`QueryCostmap`]), the entry points ([`dense_costmap`], [`min_plus_distance_at`],
//! [`PixelMap::query_costmap`]) and the choice of the reference frame r* (Eq. 4). The distances are
//! computed by [`MinPlusDistance`] (the `min_plus` child module): an exact SIMD kernel whose results
//! are bit-identical to the brute-force loop ([`dense_costmap_brute_force`]), dispatched at run time
//! ([`SimdPath`]). Another implementation (a GPU, in `mnav-gpu`) plugs in through [`MinPlusBackend`].

mod min_plus;

pub use min_plus::{MinPlusDistance, SimdPath};

use crate::geometry::{ImageSize, Pixel, Point3, Pointmap, distance};
use crate::graph::PixelMap;
use crate::plan::NodeCosts;
use crate::{CoreError, Query};
use min_plus::ChosenPixels;

/// A dense per-pixel cost-to-goal image (metres; `+inf` where invalid or unreachable), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct WayPixelCostmap {
    pub size: ImageSize,
    pub costs: Vec<f32>,
}

impl WayPixelCostmap {
    pub fn at(&self, p: Pixel) -> f32 {
        if self.size.contains(p) {
            self.costs[self.size.index(p) as usize]
        } else {
            f32::INFINITY
        }
    }

    /// Estimated metres to the goal from the camera: the least (floor distance to a pixel's point +
    /// that pixel's cost to goal) over the view — Eq. 5 evaluated at the camera, with the distance
    /// measured on the floor plane (camera x and z; y is the vertical), as the robot travels and as
    /// the evaluation's success distance is measured. `None` when no pixel has a point and a finite
    /// cost.
    pub fn cost_to_go(&self, pointmap: &Pointmap) -> Option<f32> {
        let mut best = f32::INFINITY;
        for (i, &c) in self.costs.iter().enumerate() {
            if !c.is_finite() {
                continue;
            }
            let p = Pixel {
                x: i as u32 % self.size.width,
                y: i as u32 / self.size.width,
            };
            if let Some(point) = pointmap.get(p) {
                best = best.min(point[0].hypot(point[2]) + c);
            }
        }
        best.is_finite().then_some(best)
    }
}

/// Sources of known cost, stored as structure of arrays for the inner loops.
#[derive(Debug, Clone, Default)]
pub struct CostSources {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    c: Vec<f32>,
}

impl CostSources {
    /// Keeps sources with a valid point and a finite cost (others can never be the minimum).
    pub fn new(points: &[Point3], costs: &[f32]) -> Self {
        let mut out = CostSources::default();
        for (p, &c) in points.iter().zip(costs) {
            if c.is_finite() && crate::geometry::is_valid_point(p) {
                out.x.push(p[0]);
                out.y.push(p[1]);
                out.z.push(p[2]);
                out.c.push(c);
            }
        }
        out
    }

    pub fn len(&self) -> usize {
        self.c.len()
    }

    pub fn is_empty(&self) -> bool {
        self.c.is_empty()
    }

    #[inline]
    fn point(&self, i: usize) -> Point3 {
        [self.x[i], self.y[i], self.z[i]]
    }

    /// Source `i`: its point and cost (for other backends, e.g. GPU kernels).
    pub fn source(&self, i: usize) -> (Point3, f32) {
        (self.point(i), self.c[i])
    }
}

/// The dense WayPixel costmap (Eq. 5) of one image: every valid pixel gets
/// `min_m (D3D(u, m) + c_m)` over the sources (for a source pixel itself that includes its own
/// cost at distance 0); invalid pixels get `+inf`.
pub fn dense_costmap(pointmap: &Pointmap, sources: &CostSources) -> WayPixelCostmap {
    dense_costmap_with(pointmap, sources, SimdPath::current())
}

/// [`dense_costmap`] with a chosen instruction set (every path gives the same bits; for tests and
/// benchmarks).
pub fn dense_costmap_with(pointmap: &Pointmap, sources: &CostSources, path: SimdPath) -> WayPixelCostmap {
    let size = pointmap.size();
    let mut costs = vec![f32::INFINITY; size.pixel_count()];
    MinPlusDistance::dense(pointmap, sources).solve(&mut costs, path);
    WayPixelCostmap { size, costs }
}

/// The same costmap by the H·W·M loop: the reference the fast path is tested against.
pub fn dense_costmap_brute_force(pointmap: &Pointmap, sources: &CostSources) -> WayPixelCostmap {
    let size = pointmap.size();
    let costs = pointmap
        .points()
        .iter()
        .map(|p| {
            if !crate::geometry::is_valid_point(p) {
                return f32::INFINITY;
            }
            (0..sources.len()).fold(f32::INFINITY, |best, k| {
                best.min(distance(p, &sources.point(k)) + sources.c[k])
            })
        })
        .collect();
    WayPixelCostmap { size, costs }
}

/// `min_m (D3D(u, m) + c_m)` for chosen pixels of one pointmap (`+inf` for pixels without a valid
/// point, outside the image, or when no source is finite).
pub fn min_plus_distance_at(pointmap: &Pointmap, pixels: &[Pixel], sources: &CostSources) -> Vec<f32> {
    min_plus_distance_at_with(pointmap, pixels, sources, SimdPath::current())
}

/// [`min_plus_distance_at`] with a chosen instruction set (for tests and benchmarks).
pub fn min_plus_distance_at_with(
    pointmap: &Pointmap,
    pixels: &[Pixel],
    sources: &CostSources,
    path: SimdPath,
) -> Vec<f32> {
    let mut out = vec![f32::INFINITY; pixels.len()];
    MinPlusDistance::chosen(pointmap.size(), sources, ChosenPixels { pointmap, pixels })
        .solve(&mut out, path);
    out
}

/// Result of costing one query image against the map (Eqs. 3–5).
#[derive(Debug, Clone, PartialEq)]
pub struct QueryCostmap {
    /// The chosen reference frame r* (Eq. 4).
    pub reference_frame: u32,
    /// Median bridging cost of every submap frame's matched pixels, in the query's order.
    pub medians: Vec<(u32, f32)>,
    /// Matched query pixels that received a finite cost (the sparse costmap's size).
    pub sparse_pixels: usize,
    pub costmap: WayPixelCostmap,
}

/// Median of costs with `+inf` counted (unreachable matches push a frame's median up); the lower
/// middle element for even counts; `+inf` for none.
pub fn median_cost(costs: &[f32]) -> f32 {
    if costs.is_empty() {
        return f32::INFINITY;
    }
    let mut v = costs.to_vec();
    let mid = (v.len() - 1) / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    *m
}

/// Where the min-plus distances of Eqs. 3 and 5 are computed: [`CpuMinPlus`] (this module), or
/// another implementation with the same answers within float rounding (a GPU, in `mnav-gpu`).
pub trait MinPlusBackend {
    /// [`dense_costmap`].
    fn dense_costmap(&self, pointmap: &Pointmap, sources: &CostSources) -> WayPixelCostmap;
    /// [`min_plus_distance_at`].
    fn min_plus_distance_at(&self, pointmap: &Pointmap, pixels: &[Pixel], sources: &CostSources) -> Vec<f32>;
}

/// The CPU implementation of [`MinPlusBackend`].
#[derive(Debug, Clone, Copy, Default)]
pub struct CpuMinPlus;

impl MinPlusBackend for CpuMinPlus {
    fn dense_costmap(&self, pointmap: &Pointmap, sources: &CostSources) -> WayPixelCostmap {
        dense_costmap(pointmap, sources)
    }

    fn min_plus_distance_at(&self, pointmap: &Pointmap, pixels: &[Pixel], sources: &CostSources) -> Vec<f32> {
        min_plus_distance_at(pointmap, pixels, sources)
    }
}

impl PixelMap {
    /// Sources of one map frame: its members' points and their nodes' costs.
    pub fn frame_sources(&self, frame: u32, costs: &NodeCosts) -> CostSources {
        CostSources::new(self.frame_points(frame), &self.frame_member_costs(frame, costs))
    }

    /// Bridging costs (Eq. 3) of pixels of map frame `frame`:
    /// `min over the frame's nodes k of (D3D(p, k) + C(k))`, using the frame's own pointmap.
    pub fn bridging_costs(
        &self,
        frame: u32,
        frame_pointmap: &Pointmap,
        pixels: &[Pixel],
        costs: &NodeCosts,
    ) -> Vec<f32> {
        min_plus_distance_at(frame_pointmap, pixels, &self.frame_sources(frame, costs))
    }

    /// The dense costmap of a map frame itself (precomputed per frame for localisation).
    pub fn frame_costmap(&self, frame: u32, frame_pointmap: &Pointmap, costs: &NodeCosts) -> WayPixelCostmap {
        dense_costmap(frame_pointmap, &self.frame_sources(frame, costs))
    }

    /// Costs one query (Eqs. 3–5): bridging costs of each submap frame's matched pixels, r* by the
    /// least median, costs transferred to the matched query pixels, then densified over the query's
    /// pointmap. `reference_pointmaps[i]` is the pointmap of `query.references[i].frame`.
    pub fn query_costmap(
        &self,
        query: &Query,
        reference_pointmaps: &[&Pointmap],
        costs: &NodeCosts,
    ) -> Result<QueryCostmap, CoreError> {
        self.query_costmap_with(query, reference_pointmaps, costs, &CpuMinPlus)
    }

    /// [`Self::query_costmap`] with the min-plus distances computed by `backend`.
    pub fn query_costmap_with(
        &self,
        query: &Query,
        reference_pointmaps: &[&Pointmap],
        costs: &NodeCosts,
        backend: &dyn MinPlusBackend,
    ) -> Result<QueryCostmap, CoreError> {
        let size = self.image_size;
        if costs.0.len() != self.node_count() {
            return Err(CoreError::CostCount {
                expected: self.node_count(),
                found: costs.0.len(),
            });
        }
        let frames = self.frame_count() as u32;
        let mut medians = Vec::with_capacity(query.references.len());
        let mut bridged: Vec<Vec<f32>> = Vec::with_capacity(query.references.len());
        for (reference, pointmap) in query.references.iter().zip(reference_pointmaps) {
            if reference.frame >= frames {
                return Err(CoreError::QueryFrame {
                    frame: reference.frame,
                    frames,
                });
            }
            if pointmap.size() != size {
                return Err(CoreError::QuerySize {
                    query_width: pointmap.width(),
                    query_height: pointmap.height(),
                    map_width: size.width,
                    map_height: size.height,
                });
            }
            let map_pixels: Vec<Pixel> = reference.matches.iter().map(|m| m.1).collect();
            let c = backend.min_plus_distance_at(
                pointmap,
                &map_pixels,
                &self.frame_sources(reference.frame, costs),
            );
            medians.push((reference.frame, median_cost(&c)));
            bridged.push(c);
        }
        let chosen = choose_reference(&medians, &bridged).ok_or(CoreError::NoReachableReference)?;
        let reference = &query.references[chosen];
        // Sparse costmap: each matched query pixel takes its bridged cost (the least, if matched twice).
        let mut sparse: Vec<(Pixel, f32)> = reference
            .matches
            .iter()
            .zip(&bridged[chosen])
            .filter(|(_, c)| c.is_finite())
            .map(|(m, &c)| (m.0, c))
            .collect();
        sparse.sort_unstable_by(|a, b| (a.0.y, a.0.x).cmp(&(b.0.y, b.0.x)).then(a.1.total_cmp(&b.1)));
        sparse.dedup_by_key(|s| s.0);
        let points: Vec<Point3> = sparse
            .iter()
            .map(|(px, _)| query.pointmap.get(*px).unwrap_or([f32::NAN; 3]))
            .collect();
        let sparse_costs: Vec<f32> = sparse.iter().map(|s| s.1).collect();
        let sources = CostSources::new(&points, &sparse_costs);
        Ok(QueryCostmap {
            reference_frame: reference.frame,
            medians,
            sparse_pixels: sources.len(),
            costmap: backend.dense_costmap(&query.pointmap, &sources),
        })
    }
}

/// A submap frame is a candidate for r* only with at least this share of the best-matched
/// frame's reachable matches. A frame that shares a handful of pixels with the view (seen through a
/// door, or a few outliers) can otherwise have the least median and steer the robot at a wall; the
/// published code gets the same protection from its homography-inlier check.
pub const REFERENCE_MATCH_SHARE: f32 = 0.25;

/// Index of the reference with the least median bridging cost (first on ties) among those with at
/// least [`REFERENCE_MATCH_SHARE`] of the most reachable matches. When every such median is
/// infinite, the frame with the most finite bridged costs; `None` when no cost is finite at all.
fn choose_reference(medians: &[(u32, f32)], bridged: &[Vec<f32>]) -> Option<usize> {
    let reachable: Vec<usize> = bridged
        .iter()
        .map(|c| c.iter().filter(|v| v.is_finite()).count())
        .collect();
    let most = reachable.iter().copied().max().unwrap_or(0);
    if most == 0 {
        return None;
    }
    let enough = (REFERENCE_MATCH_SHARE * most as f32).ceil().max(1.0) as usize;
    let best = medians
        .iter()
        .enumerate()
        .filter(|(i, m)| m.1.is_finite() && reachable[*i] >= enough)
        .min_by(|a, b| a.1.1.total_cmp(&b.1.1).then(a.0.cmp(&b.0)))
        .map(|(i, _)| i);
    best.or_else(|| {
        reachable
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(&a.0)))
            .map(|(i, _)| i)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::BuildOptions;
    use crate::synthetic::{SceneSpec, synthetic_query, synthetic_teach_run};

    #[test]
    fn cost_to_go_is_the_least_floor_distance_plus_cost() {
        let size = ImageSize::new(3, 1);
        let pointmap = Pointmap::new(
            size,
            vec![[0.0, 0.4, 1.0], [0.3, 0.4, 0.4], [f32::NAN, f32::NAN, f32::NAN]],
        )
        .unwrap();
        let costmap = |costs: Vec<f32>| WayPixelCostmap { size, costs };
        // 1 m ahead at cost 0, or 0.5 m (floor distance of (0.3, 0.4)) at cost 0.3.
        let got = costmap(vec![0.0, 0.3, 0.0]).cost_to_go(&pointmap).unwrap();
        assert!((got - 0.8).abs() < 1e-6, "{got}");
        // An unreachable pixel and a pixel with no point do not count.
        let got = costmap(vec![0.0, f32::INFINITY, 0.0])
            .cost_to_go(&pointmap)
            .unwrap();
        assert!((got - 1.0).abs() < 1e-6, "{got}");
        assert_eq!(costmap(vec![f32::INFINITY; 3]).cost_to_go(&pointmap), None);
    }

    #[test]
    fn query_costmap_follows_equations_3_to_5() {
        let scene = synthetic_teach_run(&SceneSpec::small(12));
        let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
        let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[11])).unwrap();
        let query = synthetic_query(&scene, 5, 0.1, 0.05, ImageSize::new(64, 48), 2, 150);
        let refs: Vec<&Pointmap> = query
            .references
            .iter()
            .map(|r| &scene.run.pointmaps[r.frame as usize])
            .collect();
        let result = map.query_costmap(&query, &refs, &costs).unwrap();
        // Eq. 3 and 4 by brute force: every matched map pixel against every node of its frame.
        let mut best = (f32::INFINITY, u32::MAX);
        let mut chosen_costs = Vec::new();
        let bridged_all: Vec<Vec<f32>> = query
            .references
            .iter()
            .zip(&refs)
            .map(|(r, pm)| {
                let nodes = map.frame_points(r.frame);
                let node_costs = map.frame_member_costs(r.frame, &costs);
                r.matches
                    .iter()
                    .map(|(_, p)| match pm.get(*p) {
                        Some(q) => nodes
                            .iter()
                            .zip(&node_costs)
                            .fold(f32::INFINITY, |b, (n, c)| b.min(distance(&q, n) + c)),
                        None => f32::INFINITY,
                    })
                    .collect()
            })
            .collect();
        let reachable = |b: &[f32]| b.iter().filter(|c| c.is_finite()).count();
        let most = bridged_all.iter().map(|b| reachable(b)).max().unwrap();
        for (r, bridged) in query.references.iter().zip(bridged_all) {
            if (reachable(&bridged) as f32) < REFERENCE_MATCH_SHARE * most as f32 {
                continue;
            }
            let median = median_cost(&bridged);
            if median < best.0 {
                best = (median, r.frame);
                chosen_costs = r.matches.iter().map(|m| m.0).zip(bridged).collect::<Vec<_>>();
            }
        }
        assert_eq!(result.reference_frame, best.1);
        // Eq. 5 by brute force over the query pointmap.
        let mut pts = Vec::new();
        let mut cs = Vec::new();
        for (px, c) in chosen_costs {
            if let Some(p) = query.pointmap.get(px) {
                pts.push(p);
                cs.push(c);
            }
        }
        // Duplicated query pixels keep their least cost, which min-plus does anyway.
        let expected = dense_costmap_brute_force(&query.pointmap, &CostSources::new(&pts, &cs));
        assert_eq!(result.costmap, expected);
        assert!(result.costmap.costs.iter().filter(|c| c.is_finite()).count() > 64 * 48 / 2);
    }

    #[test]
    fn a_reference_with_few_matches_is_not_chosen() {
        let costs = |n: usize, c: f32| vec![c; n];
        // The second frame has the least median but a tenth of the first's matches.
        let medians = [(3, 4.0), (7, 1.0), (9, 2.5)];
        let bridged = [costs(100, 4.0), costs(10, 1.0), costs(40, 2.5)];
        assert_eq!(choose_reference(&medians, &bridged), Some(2));
        // Unreachable matches do not count toward a frame's share.
        let bridged = [costs(100, 4.0), costs(10, 1.0), costs(40, f32::INFINITY)];
        let medians = [(3, 4.0), (7, 1.0), (9, f32::INFINITY)];
        assert_eq!(choose_reference(&medians, &bridged), Some(0));
        // With enough matches the least median wins, as published.
        let bridged = [costs(100, 4.0), costs(30, 1.0), costs(40, 2.5)];
        let medians = [(3, 4.0), (7, 1.0), (9, 2.5)];
        assert_eq!(choose_reference(&medians, &bridged), Some(1));
        assert_eq!(choose_reference(&medians, &[vec![], vec![], vec![]]), None);
    }

    #[test]
    fn median_counts_unreachable() {
        assert_eq!(median_cost(&[]), f32::INFINITY);
        assert_eq!(median_cost(&[3.0]), 3.0);
        assert_eq!(median_cost(&[5.0, 1.0, f32::INFINITY]), 5.0);
        assert_eq!(median_cost(&[4.0, 1.0, 2.0, 3.0]), 2.0);
    }
}
