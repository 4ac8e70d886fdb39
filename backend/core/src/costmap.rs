//! Bridging costs, reference-frame choice and the dense WayPixel costmap (paper Eqs. 3–5).
//!
//! All three are one operation: for query points `u` and sources `m` with known costs `c_m`,
//! `cost(u) = min_m (‖u − m‖ + c_m)`. [`MinPlusDistance`] computes it exactly and fast: queries are
//! bucketed by 8×8 image tiles; a quadtree recursion over rectangles of tiles keeps, for each rectangle,
//! only the sources that can beat the best source at the centre of the rectangle's 3D box somewhere
//! in it (see [`prune`] for the bound). Leaves evaluate the survivors with
//! the very expression the brute-force loop uses, so results are bit-identical to it.

use crate::emst::lane_minimum;
use crate::geometry::{Aabb, ImageSize, Pixel, Point3, Pointmap, distance};
use crate::graph::PixelMap;
use crate::plan::NodeCosts;
use crate::{CoreError, Query};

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
}

const TILE: u32 = 8;
/// Stop splitting a rectangle once this few sources survive: evaluating them directly is cheaper.
const DIRECT_SOURCES: usize = 48;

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
}

/// Exact `min_m (‖u − m‖ + c_m)` over pixels of one image grid.
#[derive(Debug)]
pub struct MinPlusDistance<'a> {
    sources: &'a CostSources,
    tiles_x: u32,
    tiles_y: u32,
    tile_boxes: Vec<Aabb>,
    /// Query items bucketed by tile: `tile_offsets[t]..tile_offsets[t + 1]`.
    tile_offsets: Vec<u32>,
    /// Query points, structure of arrays, in tile order.
    item_x: Vec<f32>,
    item_y: Vec<f32>,
    item_z: Vec<f32>,
    item_slots: Vec<u32>,
}

impl<'a> MinPlusDistance<'a> {
    /// Prepares queries: `(pixel, point)` pairs, each answer written to `out[slot]` by [`Self::solve`].
    fn new(
        size: ImageSize,
        sources: &'a CostSources,
        queries: impl Iterator<Item = (Pixel, Point3, u32)> + Clone,
    ) -> Self {
        let tiles_x = size.width.div_ceil(TILE).max(1);
        let tiles_y = size.height.div_ceil(TILE).max(1);
        let tile_count = (tiles_x * tiles_y) as usize;
        let tile_of = |p: Pixel| ((p.y / TILE) * tiles_x + p.x / TILE) as usize;
        // Two passes over the queries (count per tile, then place) instead of collecting them.
        let mut tile_offsets = vec![0u32; tile_count + 1];
        for (p, _, _) in queries.clone() {
            tile_offsets[tile_of(p) + 1] += 1;
        }
        let count = tile_offsets.iter().map(|&c| c as usize).sum::<usize>();
        for t in 0..tile_count {
            tile_offsets[t + 1] += tile_offsets[t];
        }
        let mut cursor = tile_offsets[..tile_count].to_vec();
        let mut item_x = vec![0f32; count];
        let mut item_y = vec![0f32; count];
        let mut item_z = vec![0f32; count];
        let mut item_slots = vec![0u32; count];
        let mut tile_boxes = vec![Aabb::EMPTY; tile_count];
        for (p, point, slot) in queries {
            let t = tile_of(p);
            let i = cursor[t] as usize;
            cursor[t] += 1;
            (item_x[i], item_y[i], item_z[i]) = (point[0], point[1], point[2]);
            item_slots[i] = slot;
            tile_boxes[t].grow(&point);
        }
        Self {
            sources,
            tiles_x,
            tiles_y,
            tile_boxes,
            tile_offsets,
            item_x,
            item_y,
            item_z,
            item_slots,
        }
    }

    fn solve(&self, out: &mut [f32]) {
        if self.sources.is_empty() || self.item_slots.is_empty() {
            return;
        }
        let all = Candidates {
            len: self.sources.len(),
            x: self.sources.x.clone(),
            y: self.sources.y.clone(),
            z: self.sources.z.clone(),
            c: self.sources.c.clone(),
        };
        let mut levels = vec![all];
        let mut scratch = PruneScratch::with_capacity(self.sources.len());
        self.recurse(
            0,
            self.tiles_x,
            0,
            self.tiles_y,
            0,
            &mut levels,
            &mut scratch,
            out,
        );
    }

    /// Prunes `levels[depth]` for the rectangle of tiles into `levels[depth + 1]`, then either
    /// evaluates the rectangle's items or splits it in four.
    #[allow(clippy::too_many_arguments)]
    fn recurse(
        &self,
        x0: u32,
        x1: u32,
        y0: u32,
        y1: u32,
        depth: usize,
        levels: &mut Vec<Candidates>,
        scratch: &mut PruneScratch,
        out: &mut [f32],
    ) {
        let mut bbox = Aabb::EMPTY;
        for ty in y0..y1 {
            for tx in x0..x1 {
                bbox = bbox.union(&self.tile_boxes[(ty * self.tiles_x + tx) as usize]);
            }
        }
        if bbox.is_empty() {
            return;
        }
        if levels.len() <= depth + 1 {
            levels.push(Candidates::with_capacity(self.sources.len()));
        }
        let (parents, children) = levels.split_at_mut(depth + 1);
        let survivors = &mut children[0];
        prune(&parents[depth], &bbox, survivors, scratch);
        let single_tile = x1 - x0 == 1 && y1 - y0 == 1;
        if single_tile || survivors.len() <= DIRECT_SOURCES {
            for ty in y0..y1 {
                for tx in x0..x1 {
                    let t = (ty * self.tiles_x + tx) as usize;
                    let range = self.tile_offsets[t] as usize..self.tile_offsets[t + 1] as usize;
                    let best = &mut scratch.best;
                    best.clear();
                    best.resize(range.len(), f32::INFINITY);
                    survivors.evaluate_into(
                        &self.item_x[range.clone()],
                        &self.item_y[range.clone()],
                        &self.item_z[range.clone()],
                        best,
                    );
                    for (&slot, &b) in self.item_slots[range].iter().zip(best.iter()) {
                        out[slot as usize] = b;
                    }
                }
            }
            return;
        }
        let xm = if x1 - x0 > 1 { (x0 + x1) / 2 } else { x1 };
        let ym = if y1 - y0 > 1 { (y0 + y1) / 2 } else { y1 };
        for (ya, yb) in [(y0, ym), (ym, y1)] {
            for (xa, xb) in [(x0, xm), (xm, x1)] {
                if xa < xb && ya < yb {
                    self.recurse(xa, xb, ya, yb, depth + 1, levels, scratch, out);
                }
            }
        }
    }
}

/// Candidate sources of one recursion level, structure of arrays. The arrays keep the length of the
/// full source set; `len` says how many are in use, so a level is refilled without clearing.
#[derive(Debug)]
struct Candidates {
    len: usize,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    c: Vec<f32>,
}

impl Candidates {
    fn with_capacity(n: usize) -> Self {
        Self {
            len: 0,
            x: vec![0.0; n],
            y: vec![0.0; n],
            z: vec![0.0; n],
            c: vec![0.0; n],
        }
    }

    fn len(&self) -> usize {
        self.len
    }

    /// `best[i] = min(best[i], min_m (‖p_i − m‖ + c_m))` for a tile's points, with the same
    /// expression as the brute-force loop. Points are the inner loop, so it vectorises.
    fn evaluate_into(&self, px: &[f32], py: &[f32], pz: &[f32], best: &mut [f32]) {
        let n = best.len();
        let (px, py, pz) = (&px[..n], &py[..n], &pz[..n]);
        for k in 0..self.len {
            let (sx, sy, sz, sc) = (self.x[k], self.y[k], self.z[k], self.c[k]);
            for i in 0..n {
                let dx = px[i] - sx;
                let dy = py[i] - sy;
                let dz = pz[i] - sz;
                let v = (dx * dx + dy * dy + dz * dz).sqrt() + sc;
                best[i] = if v < best[i] { v } else { best[i] };
            }
        }
    }
}

/// Keeps the sources of `parent` that may be the minimum somewhere in `bbox`.
///
/// With `c` the box centre, `r` its half-diagonal and `k` the best source at `c`, a source `m` loses
/// to `k` everywhere in the box when `v_m(c) − v_k(c) > r · G`, where `G` bounds the gradient of
/// `|u − m| − |u − k|` over the ball of radius `r`: `|û_m − û_k| + 2r/|c − m| + 2r/|c − k|` (each unit
/// vector turns by at most `2r/d`), and never more than 2. Sources in nearly the same direction as
/// `k` — the many near-ties that a distance-like cost field produces — get a small `G` and are
/// dropped unless they nearly tie at `c`; a plain box bound (slack ≈ 2r for every source) cannot.
fn prune(parent: &Candidates, bbox: &Aabb, out: &mut Candidates, scratch: &mut PruneScratch) {
    out.len = 0;
    let n = parent.len();
    if n == 0 {
        return;
    }
    let c = [
        0.5 * (bbox.min[0] + bbox.max[0]),
        0.5 * (bbox.min[1] + bbox.max[1]),
        0.5 * (bbox.min[2] + bbox.max[2]),
    ];
    let r = bbox.max_distance_squared(&c).sqrt();
    let (xs, ys, zs, cs) = (&parent.x[..n], &parent.y[..n], &parent.z[..n], &parent.c[..n]);
    // Each pass is a straight loop over equal-length slices so that it vectorises.
    let distances = &mut scratch.distances[..n];
    let values = &mut scratch.values[..n];
    for i in 0..n {
        let (dx, dy, dz) = (c[0] - xs[i], c[1] - ys[i], c[2] - zs[i]);
        let d = (dx * dx + dy * dy + dz * dz).sqrt();
        distances[i] = d;
        values[i] = d + cs[i];
    }
    let vk = lane_minimum(values);
    let k = values.iter().position(|&v| v == vk).unwrap_or(0);
    let dk = distances[k];
    let inv_dk = 1.0 / dk.max(1e-30);
    let unit_k = [
        (c[0] - xs[k]) * inv_dk,
        (c[1] - ys[k]) * inv_dk,
        (c[2] - zs[k]) * inv_dk,
    ];
    // Bounds and final values round differently; the margins keep every test conservative.
    let margin = (vk.abs() + r) * 1e-5 + 1e-6;
    let two_r = 2.0 * r;
    let k_term = if dk > two_r { two_r * inv_dk } else { 2.0 };
    let cap = two_r * (1.0 + 1e-4) + 1e-6;
    let keep = &mut scratch.keep[..n];
    for i in 0..n {
        let d = distances[i];
        let slack = values[i] - vk - margin;
        let inv = 1.0 / d.max(1e-30);
        let ex = (c[0] - xs[i]) * inv - unit_k[0];
        let ey = (c[1] - ys[i]) * inv - unit_k[1];
        let ez = (c[2] - zs[i]) * inv - unit_k[2];
        let turn = (ex * ex + ey * ey + ez * ez).sqrt();
        let g = turn + two_r * inv + k_term;
        let gradient = if g < 2.0 { g } else { 2.0 };
        // Unit vectors carry rounding of their own: the bound is widened by a relative hair.
        let within_gradient = slack <= r * gradient * (1.0 + 1e-4) + 1e-6;
        // `d <= 2r`: the gradient may reach its cap of 2, so only the cap decides.
        let kept = slack <= 0.0 || (slack <= cap && (d <= two_r || within_gradient));
        keep[i] = u8::from(kept);
    }
    let mut w = 0usize;
    for i in 0..n {
        out.x[w] = xs[i];
        out.y[w] = ys[i];
        out.z[w] = zs[i];
        out.c[w] = cs[i];
        w += keep[i] as usize;
    }
    out.len = w;
}

/// Reused buffers of [`prune`], as long as the full source set.
#[derive(Debug, Default)]
struct PruneScratch {
    best: Vec<f32>,
    distances: Vec<f32>,
    values: Vec<f32>,
    keep: Vec<u8>,
}

impl PruneScratch {
    fn with_capacity(n: usize) -> Self {
        Self {
            best: Vec::new(),
            distances: vec![0.0; n],
            values: vec![0.0; n],
            keep: vec![0; n],
        }
    }
}

/// The dense WayPixel costmap (Eq. 5) of one image: every valid pixel gets
/// `min_m (D3D(u, m) + c_m)` over the sources (for a source pixel itself that includes its own
/// cost at distance 0); invalid pixels get `+inf`.
pub fn dense_costmap(pointmap: &Pointmap, sources: &CostSources) -> WayPixelCostmap {
    let size = pointmap.size();
    let mut costs = vec![f32::INFINITY; size.pixel_count()];
    let queries = pointmap
        .points()
        .iter()
        .enumerate()
        .filter(|(_, p)| crate::geometry::is_valid_point(p))
        .map(|(i, p)| (size.pixel(i as u32), *p, i as u32));
    MinPlusDistance::new(size, sources, queries).solve(&mut costs);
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
    let size = pointmap.size();
    let mut out = vec![f32::INFINITY; pixels.len()];
    let queries = pixels
        .iter()
        .enumerate()
        .filter_map(|(slot, &px)| pointmap.get(px).map(|p| (px, p, slot as u32)));
    MinPlusDistance::new(size, sources, queries).solve(&mut out);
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
            let c = self.bridging_costs(reference.frame, pointmap, &map_pixels, costs);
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
            costmap: dense_costmap(&query.pointmap, &sources),
        })
    }
}

/// Index of the reference with the least median bridging cost (first on ties). When every median is
/// infinite, the frame with the most finite bridged costs; `None` when no cost is finite at all.
fn choose_reference(medians: &[(u32, f32)], bridged: &[Vec<f32>]) -> Option<usize> {
    let best = medians
        .iter()
        .enumerate()
        .filter(|(_, m)| m.1.is_finite())
        .min_by(|a, b| a.1.1.total_cmp(&b.1.1).then(a.0.cmp(&b.0)))
        .map(|(i, _)| i);
    best.or_else(|| {
        bridged
            .iter()
            .enumerate()
            .map(|(i, c)| (i, c.iter().filter(|v| v.is_finite()).count()))
            .filter(|&(_, n)| n > 0)
            .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))
            .map(|(i, _)| i)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::BuildOptions;
    use crate::synthetic::{SceneSpec, synthetic_query, synthetic_teach_run};
    use proptest::prelude::*;

    /// Random pointmaps with smooth surfaces, depth jumps and invalid pixels; random sources.
    fn pointmap_and_sources() -> impl Strategy<Value = (Pointmap, Vec<Point3>, Vec<f32>)> {
        (1u32..40, 1u32..30, any::<u64>(), 0usize..80).prop_map(|(w, h, seed, m)| {
            let mut rng = crate::synthetic::SplitMix64::new(seed);
            let size = ImageSize::new(w, h);
            let points = (0..size.pixel_count())
                .map(|i| {
                    let (x, y) = ((i as u32 % w) as f32, (i as u32 / w) as f32);
                    match rng.below(10) {
                        0 => [f32::NAN; 3],
                        1 => [0.0, 0.0, -1.0],
                        2 => [x, y, 20.0 * rng.unit() + 0.1],
                        _ => [x * 0.05, y * 0.05, 2.0 + 0.01 * x + rng.unit() * 0.01],
                    }
                })
                .collect();
            let sources = (0..m)
                .map(|_| [rng.unit() * 2.0, rng.unit() * 1.5, 0.5 + rng.unit() * 4.0])
                .collect();
            let costs = (0..m)
                .map(|_| {
                    if rng.below(8) == 0 {
                        f32::INFINITY
                    } else {
                        rng.unit() * 10.0
                    }
                })
                .collect();
            (Pointmap::new(size, points).unwrap(), sources, costs)
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]
        #[test]
        fn dense_equals_brute_force((pm, points, costs) in pointmap_and_sources()) {
            let sources = CostSources::new(&points, &costs);
            let fast = dense_costmap(&pm, &sources);
            let slow = dense_costmap_brute_force(&pm, &sources);
            prop_assert_eq!(fast.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>(),
                            slow.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>());
        }

        #[test]
        fn sparse_queries_equal_brute_force((pm, points, costs) in pointmap_and_sources(), pick in any::<u64>()) {
            let sources = CostSources::new(&points, &costs);
            let mut rng = crate::synthetic::SplitMix64::new(pick);
            let size = pm.size();
            let pixels: Vec<Pixel> = (0..rng.below(50))
                .map(|_| Pixel::new(rng.below(size.width as usize + 2) as u32, rng.below(size.height as usize) as u32))
                .collect();
            let fast = min_plus_distance_at(&pm, &pixels, &sources);
            let slow = dense_costmap_brute_force(&pm, &sources);
            for (px, c) in pixels.iter().zip(fast) {
                prop_assert_eq!(c.to_bits(), slow.at(*px).to_bits());
            }
        }
    }

    #[test]
    fn dense_equals_brute_force_on_a_rendered_scene() {
        let scene = synthetic_teach_run(&SceneSpec::small(6));
        let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
        let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[5])).unwrap();
        for f in 0..6u32 {
            let pm = &scene.run.pointmaps[f as usize];
            let sources = map.frame_sources(f, &costs);
            assert_eq!(
                map.frame_costmap(f, pm, &costs),
                dense_costmap_brute_force(pm, &sources)
            );
        }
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
        for (r, pm) in query.references.iter().zip(&refs) {
            let nodes = map.frame_points(r.frame);
            let node_costs = map.frame_member_costs(r.frame, &costs);
            let bridged: Vec<f32> = r
                .matches
                .iter()
                .map(|(_, p)| match pm.get(*p) {
                    Some(q) => nodes
                        .iter()
                        .zip(&node_costs)
                        .fold(f32::INFINITY, |b, (n, c)| b.min(distance(&q, n) + c)),
                    None => f32::INFINITY,
                })
                .collect();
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
    fn median_counts_unreachable() {
        assert_eq!(median_cost(&[]), f32::INFINITY);
        assert_eq!(median_cost(&[3.0]), 3.0);
        assert_eq!(median_cost(&[5.0, 1.0, f32::INFINITY]), 5.0);
        assert_eq!(median_cost(&[4.0, 1.0, 2.0, 3.0]), 2.0);
    }
}
