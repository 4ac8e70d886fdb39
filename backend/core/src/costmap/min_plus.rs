//! The exact min-plus kernel behind the costmaps: `min_m (‖u − m‖ + c_m)` for many query points `u`
//! against sources `m` of known cost `c_m`, bit-identical to the brute-force loop.
//!
//! Queries are grouped by 8×8 image tiles (a dense image's pixels are read straight from the
//! pointmap tile by tile, chosen pixels are bucketed); a quadtree recursion over rectangles of
//! tiles keeps, for each rectangle, only the sources that can beat the best source at the centre of
//! the rectangle's 3D box somewhere in it (see `prune` for the bound). Leaves test each survivor
//! against each pixel's running best without a square root (see `EvaluateTile`) and evaluate the
//! few that may win with the very expression the brute-force loop uses, so results are
//! bit-identical to it. The kernels are written once over `pulp`'s safe SIMD abstraction and
//! dispatched at run time (AVX-512, AVX2 or scalar, [`SimdPath`]); large images are solved in
//! parallel bands of tile rows.

use super::CostSources;
use crate::geometry::{Aabb, ImageSize, Pixel, Point3, Pointmap, distance};
use pulp::{Simd, WithSimd};

const TILE: u32 = 8;
/// Stop splitting a rectangle once this few sources survive: evaluating them directly is cheaper.
const DIRECT_SOURCES: usize = 48;
/// Problems with this many query items are solved in parallel bands of tile rows.
const PARALLEL_ITEMS: usize = 16_384;
/// Bands per problem: a few per core (two here) so that work stealing evens out unequal bands.
const BANDS: usize = 6;
/// Every tile's query range is padded to a multiple of the widest SIMD width (AVX-512, 16 × f32), so
/// that the kernels only ever see whole vectors. Padding repeats the tile's last point.
const PAD: usize = 16;
/// Slot of a padding item: its result is dropped.
const NO_SLOT: u32 = u32::MAX;

pub use crate::simd::SimdPath;

/// Query pixels chosen by the caller, visited twice (count per tile, then place) rather than
/// collected.
pub(super) struct ChosenPixels<'p> {
    pub(super) pointmap: &'p Pointmap,
    pub(super) pixels: &'p [Pixel],
}

impl ChosenPixels<'_> {
    /// Calls `f(pixel, point, slot)` for each chosen pixel with a valid point; the answer for
    /// `pixels[i]` goes to slot `i`.
    fn visit(&self, mut f: impl FnMut(Pixel, &Point3, u32)) {
        for (slot, &px) in self.pixels.iter().enumerate() {
            if let Some(p) = self.pointmap.get(px) {
                f(px, &p, slot as u32);
            }
        }
    }
}

/// Where the query points of each tile come from.
#[derive(Debug)]
enum Items<'p> {
    /// Every valid pixel of a pointmap, gathered straight from it when its tile is evaluated; the
    /// answer goes to the pixel's row-major slot. No bucketing pass and no image-sized temporaries:
    /// bucketing, the page faults of its fresh buffers and the final scatter were about a fifth of
    /// a dense solve, and a tile's 8 rows of 8 points are cheap to gather (they are still in cache
    /// from the pass that computed the tile boxes).
    Dense(&'p Pointmap),
    /// Chosen pixels, bucketed by tile up front (they are few and scattered over the image).
    Bucketed(Buckets),
}

/// Query items bucketed by tile.
#[derive(Debug)]
struct Buckets {
    /// Items of tile `t`: `tile_offsets[t]..tile_offsets[t + 1]`, padded to [`PAD`].
    tile_offsets: Vec<u32>,
    /// Query points, structure of arrays, in tile order.
    item_x: Vec<f32>,
    item_y: Vec<f32>,
    item_z: Vec<f32>,
    /// Where each item's answer goes ([`NO_SLOT`] for padding).
    item_slots: Vec<u32>,
}

/// Exact `min_m (‖u − m‖ + c_m)` over pixels of one image grid.
#[derive(Debug)]
pub struct MinPlusDistance<'a> {
    sources: &'a CostSources,
    tiles_x: u32,
    tiles_y: u32,
    tile_boxes: Vec<Aabb>,
    items: Items<'a>,
    /// Valid query points (decides whether to solve in parallel).
    query_count: usize,
}

/// One band of tile rows `y0..y1` and the part of the results it owns, starting at index `base`.
type Band<'o> = (u32, u32, usize, &'o mut [f32]);

impl<'a> MinPlusDistance<'a> {
    /// Prepares every valid pixel of `pointmap`; [`Self::solve`] writes pixel `i`'s answer to
    /// `out[i]`. Only the tile boxes are computed here; points are read again tile by tile.
    pub(super) fn dense(pointmap: &'a Pointmap, sources: &'a CostSources) -> Self {
        let size = pointmap.size();
        let tiles_x = size.width.div_ceil(TILE).max(1);
        let tiles_y = size.height.div_ceil(TILE).max(1);
        let mut tile_boxes = vec![Aabb::EMPTY; (tiles_x * tiles_y) as usize];
        let mut query_count = 0;
        let w = size.width as usize;
        // Rows and runs of `TILE` columns directly: no division per pixel.
        for (y, row) in pointmap.points().chunks_exact(w.max(1)).enumerate() {
            let first = (y / TILE as usize) * tiles_x as usize;
            let boxes = &mut tile_boxes[first..first + tiles_x as usize];
            for (tile_box, run) in boxes.iter_mut().zip(row.chunks(TILE as usize)) {
                for p in run {
                    if crate::geometry::is_valid_point(p) {
                        tile_box.grow(p);
                        query_count += 1;
                    }
                }
            }
        }
        Self {
            sources,
            tiles_x,
            tiles_y,
            tile_boxes,
            items: Items::Dense(pointmap),
            query_count,
        }
    }

    /// Prepares chosen pixels, each answer written to `out[slot]` by [`Self::solve`].
    pub(super) fn chosen(size: ImageSize, sources: &'a CostSources, queries: ChosenPixels) -> Self {
        let tiles_x = size.width.div_ceil(TILE).max(1);
        let tiles_y = size.height.div_ceil(TILE).max(1);
        let tile_count = (tiles_x * tiles_y) as usize;
        let tile_of = |p: Pixel| ((p.y / TILE) * tiles_x + p.x / TILE) as usize;
        // Two passes over the queries (count per tile, then place) instead of collecting them.
        let mut counts = vec![0u32; tile_count];
        queries.visit(|p, _, _| counts[tile_of(p)] += 1);
        let mut tile_offsets = vec![0u32; tile_count + 1];
        for t in 0..tile_count {
            tile_offsets[t + 1] = tile_offsets[t] + (counts[t] as usize).next_multiple_of(PAD) as u32;
        }
        let count = tile_offsets[tile_count] as usize;
        let mut cursor = tile_offsets[..tile_count].to_vec();
        let mut item_x = vec![0f32; count];
        let mut item_y = vec![0f32; count];
        let mut item_z = vec![0f32; count];
        let mut item_slots = vec![NO_SLOT; count];
        let mut tile_boxes = vec![Aabb::EMPTY; tile_count];
        let mut query_count = 0;
        queries.visit(|p, point, slot| {
            let t = tile_of(p);
            let i = cursor[t] as usize;
            cursor[t] += 1;
            (item_x[i], item_y[i], item_z[i]) = (point[0], point[1], point[2]);
            item_slots[i] = slot;
            tile_boxes[t].grow(point);
            query_count += 1;
        });
        for t in 0..tile_count {
            let (end, filled) = (tile_offsets[t + 1] as usize, cursor[t] as usize);
            if filled > tile_offsets[t] as usize {
                let last = filled - 1;
                for i in filled..end {
                    (item_x[i], item_y[i], item_z[i]) = (item_x[last], item_y[last], item_z[last]);
                }
            }
        }
        Self {
            sources,
            tiles_x,
            tiles_y,
            tile_boxes,
            items: Items::Bucketed(Buckets {
                tile_offsets,
                item_x,
                item_y,
                item_z,
                item_slots,
            }),
            query_count,
        }
    }

    /// Writes every query's answer to its slot of `out` (dense: one slot per pixel).
    pub(super) fn solve(&self, out: &mut [f32], path: SimdPath) {
        if self.sources.is_empty() || self.query_count == 0 {
            return;
        }
        // Bands of tile rows are independent (each starts from every source), so large problems
        // run them in parallel; each band owns a contiguous slice of the results.
        let bands = if self.query_count >= PARALLEL_ITEMS {
            (self.tiles_y as usize).min(BANDS)
        } else {
            1
        };
        let rows = |band: usize| {
            let y0 = (band * self.tiles_y as usize / bands) as u32;
            let y1 = ((band + 1) * self.tiles_y as usize / bands) as u32;
            (y0, y1)
        };
        match &self.items {
            Items::Dense(pointmap) => {
                // Tile rows are pixel rows `TILE·y0..TILE·y1`, row-major: contiguous in `out`.
                let (w, h) = (pointmap.width() as usize, pointmap.height() as usize);
                let ends = (0..bands).map(|band| (rows(band).1 as usize * TILE as usize).min(h) * w);
                self.run_bands(split_bands(out, bands, rows, ends), path);
            }
            Items::Bucketed(buckets) => {
                let mut item_best = vec![f32::INFINITY; buckets.item_slots.len()];
                let ends = (0..bands)
                    .map(|band| buckets.tile_offsets[(rows(band).1 * self.tiles_x) as usize] as usize);
                self.run_bands(split_bands(&mut item_best, bands, rows, ends), path);
                for (&slot, &b) in buckets.item_slots.iter().zip(&item_best) {
                    if slot != NO_SLOT {
                        out[slot as usize] = b;
                    }
                }
            }
        }
    }

    /// Solves each band, in parallel when there are several.
    fn run_bands(&self, jobs: Vec<Band>, path: SimdPath) {
        let run = |(y0, y1, base, best): Band| {
            let mut work = Workspace::new(self.sources, base);
            self.recurse(path, 0, self.tiles_x, y0, y1, 0, &mut work, best);
        };
        if jobs.len() > 1 {
            use rayon::prelude::*;
            jobs.into_par_iter().for_each(run);
        } else {
            jobs.into_iter().for_each(run);
        }
    }

    /// Prunes `levels[depth]` for the rectangle of tiles into `levels[depth + 1]`, then either
    /// evaluates the rectangle's items or splits it in four.
    #[allow(clippy::too_many_arguments)]
    fn recurse(
        &self,
        path: SimdPath,
        x0: u32,
        x1: u32,
        y0: u32,
        y1: u32,
        depth: usize,
        work: &mut Workspace,
        item_best: &mut [f32],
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
        if work.levels.len() <= depth + 1 {
            work.levels.push(Candidates::with_capacity(self.sources.len()));
        }
        let (parents, children) = work.levels.split_at_mut(depth + 1);
        let survivors = &mut children[0];
        let k = path.dispatch(Prune {
            parent: &parents[depth],
            bbox: &bbox,
            out: survivors,
            scratch: &mut work.prune,
        });
        let single_tile = x1 - x0 == 1 && y1 - y0 == 1;
        if single_tile || survivors.len() <= DIRECT_SOURCES {
            for ty in y0..y1 {
                for tx in x0..x1 {
                    let t = (ty * self.tiles_x + tx) as usize;
                    let tile_box = &self.tile_boxes[t];
                    if tile_box.is_empty() {
                        continue;
                    }
                    let o = box_centre(tile_box);
                    // The reference only sets the starting upper bound; any candidate is correct.
                    let k = if single_tile { k } else { survivors.best_at(&o) };
                    let base = work.item_base;
                    match &self.items {
                        Items::Bucketed(b) => {
                            let range = b.tile_offsets[t] as usize..b.tile_offsets[t + 1] as usize;
                            path.dispatch(EvaluateTile {
                                candidates: survivors,
                                k,
                                o,
                                px: &b.item_x[range.clone()],
                                py: &b.item_y[range.clone()],
                                pz: &b.item_z[range.clone()],
                                best: &mut item_best[range.start - base..range.end - base],
                                terms: &mut work.terms,
                            });
                        }
                        Items::Dense(pointmap) => {
                            let tile = &mut work.tile;
                            let n = tile.gather(pointmap, tx, ty);
                            let padded = n.next_multiple_of(PAD);
                            path.dispatch(EvaluateTile {
                                candidates: survivors,
                                k,
                                o,
                                px: &tile.x[..padded],
                                py: &tile.y[..padded],
                                pz: &tile.z[..padded],
                                best: &mut tile.best[..padded],
                                terms: &mut work.terms,
                            });
                            for (&slot, &b) in tile.slots[..n].iter().zip(&tile.best[..n]) {
                                item_best[slot - base] = b;
                            }
                        }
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
                    self.recurse(path, xa, xb, ya, yb, depth + 1, work, item_best);
                }
            }
        }
    }
}

/// Splits `results` into `bands` jobs: band `b` covers tile rows `rows(b)` and owns the results up
/// to `ends[b]` (exclusive, increasing).
fn split_bands<'o>(
    results: &'o mut [f32],
    bands: usize,
    rows: impl Fn(usize) -> (u32, u32),
    ends: impl Iterator<Item = usize>,
) -> Vec<Band<'o>> {
    let mut jobs = Vec::with_capacity(bands);
    let mut rest = results;
    let mut base = 0usize;
    for (band, end) in ends.enumerate() {
        let (y0, y1) = rows(band);
        let (mine, others) = std::mem::take(&mut rest).split_at_mut(end - base);
        jobs.push((y0, y1, base, mine));
        rest = others;
        base = end;
    }
    jobs
}

/// Query points per tile, padded to whole vectors of the widest path.
const TILE_ITEMS: usize = ((TILE * TILE) as usize).next_multiple_of(PAD);

/// One dense tile's valid points, gathered from the pointmap, and their answers.
#[derive(Debug)]
struct TileItems {
    x: [f32; TILE_ITEMS],
    y: [f32; TILE_ITEMS],
    z: [f32; TILE_ITEMS],
    best: [f32; TILE_ITEMS],
    /// Row-major pixel index of each gathered point.
    slots: [usize; TILE_ITEMS],
}

impl TileItems {
    fn new() -> Self {
        Self {
            x: [0.0; TILE_ITEMS],
            y: [0.0; TILE_ITEMS],
            z: [0.0; TILE_ITEMS],
            best: [f32::INFINITY; TILE_ITEMS],
            slots: [0; TILE_ITEMS],
        }
    }

    /// Gathers the valid points of tile `(tx, ty)` in row-major order, padded to a multiple of
    /// [`PAD`] by repeating the last one; returns how many are valid.
    fn gather(&mut self, pointmap: &Pointmap, tx: u32, ty: u32) -> usize {
        let (w, h) = (pointmap.width() as usize, pointmap.height() as usize);
        let (x0, y0) = ((tx * TILE) as usize, (ty * TILE) as usize);
        let (x1, y1) = ((x0 + TILE as usize).min(w), (y0 + TILE as usize).min(h));
        let points = pointmap.points();
        let mut n = 0;
        for y in y0..y1 {
            let first = y * w + x0;
            for (i, p) in points[first..y * w + x1].iter().enumerate() {
                if crate::geometry::is_valid_point(p) {
                    (self.x[n], self.y[n], self.z[n]) = (p[0], p[1], p[2]);
                    self.slots[n] = first + i;
                    n += 1;
                }
            }
        }
        if n > 0 {
            let last = n - 1;
            for i in n..n.next_multiple_of(PAD) {
                (self.x[i], self.y[i], self.z[i]) = (self.x[last], self.y[last], self.z[last]);
            }
        }
        n
    }
}

/// The centre of a box.
fn box_centre(b: &Aabb) -> Point3 {
    [
        0.5 * (b.min[0] + b.max[0]),
        0.5 * (b.min[1] + b.max[1]),
        0.5 * (b.min[2] + b.max[2]),
    ]
}

/// Reused buffers of one solve.
#[derive(Debug)]
struct Workspace {
    /// Candidates of each recursion level; level 0 is every source.
    levels: Vec<Candidates>,
    prune: PruneScratch,
    terms: TileTerms,
    tile: TileItems,
    /// Index of the first item of the band this workspace solves (its results slice starts there).
    item_base: usize,
}

impl Workspace {
    fn new(sources: &CostSources, item_base: usize) -> Self {
        let n = sources.len();
        let padded = |v: &[f32]| {
            let mut v = v.to_vec();
            v.resize(n + PAD, 0.0);
            v
        };
        let all = Candidates {
            len: n,
            x: padded(&sources.x),
            y: padded(&sources.y),
            z: padded(&sources.z),
            c: padded(&sources.c),
        };
        Self {
            levels: vec![all],
            prune: PruneScratch::with_capacity(n),
            terms: TileTerms::with_capacity(n),
            tile: TileItems::new(),
            item_base,
        }
    }
}

/// Candidate sources of one recursion level, structure of arrays. The arrays keep the length of the
/// full source set plus [`PAD`] (so kernels read whole vectors); `len` says how many are in use, so
/// a level is refilled without clearing.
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
            x: vec![0.0; n + PAD],
            y: vec![0.0; n + PAD],
            z: vec![0.0; n + PAD],
            c: vec![0.0; n + PAD],
        }
    }

    fn len(&self) -> usize {
        self.len
    }

    /// Index of the candidate with the least value at `o` (0 when there is none).
    fn best_at(&self, o: &Point3) -> usize {
        let mut best = (f32::INFINITY, 0);
        for k in 0..self.len {
            let v = distance(o, &[self.x[k], self.y[k], self.z[k]]) + self.c[k];
            if v < best.0 {
                best = (v, k);
            }
        }
        best.1
    }
}

/// Relative margin of the squared-distance pre-test of [`EvaluateTile`]: four times the rounding
/// error its few dozen float operations can accumulate (about 2.5e-6 of the magnitudes involved).
const TEST_MARGIN: f32 = 1e-5;
/// Magnitudes beyond which the pre-test could overflow: such items and sources are always evaluated.
const TEST_LIMIT: f32 = 1e30;

/// Per-candidate terms of the pre-test of one tile (see [`EvaluateTile`]), reused between tiles.
#[derive(Debug)]
struct TileTerms {
    gx: Vec<f32>,
    gy: Vec<f32>,
    gz: Vec<f32>,
    gc: Vec<f32>,
    q: Vec<f32>,
}

impl TileTerms {
    fn with_capacity(n: usize) -> Self {
        Self {
            gx: vec![0.0; n],
            gy: vec![0.0; n],
            gz: vec![0.0; n],
            gc: vec![0.0; n],
            q: vec![0.0; n],
        }
    }
}

/// `best[i] = min_m (‖p_i − m‖ + c_m)` over one tile's points and the surviving candidates, exactly.
///
/// Each value is the brute-force loop's expression, `sqrt(dx² + dy² + dz²) + c` with the same
/// operations in the same order, so the minimum is bit-identical to it. The square root is the
/// costly part (its unit does not widen with the vector), and nearly every candidate loses to the
/// running best of every lane; so a candidate is first tested without it, on 16 (8) lanes at once,
/// and only lanes that might improve are evaluated.
///
/// The test: with coordinates shifted to the tile centre `o` (`p' = p − o`, `y' = y − o`) and costs
/// shifted by `c₀` (`b' = b − c₀`, `c' = c − c₀`), candidate `m` cannot improve on the running best
/// `b` when `D² − t² > μ (|p'|² + |y'|² + b'² + c'²)`, where `D = |p − y|`, `t = b − c`. Expanded,
/// `D² − t² = |p'|² − b'² − 2 y'·p' + 2 c' b' + |y'|² − c'²`: a per-lane term, a four-term dot
/// product and a per-candidate term, four fused multiply-adds per lane. Why it is exact:
/// - every quantity above is within `|p'|² + |y'|² + b'² + c'²` in size, and the few dozen
///   roundings (shifts, products, sums) stay below 2.5e-6 of it, so `μ = 1e-5` covers them;
/// - `D² − t² > μ(…)` with `μ(…) ≥ μ D²/2` gives `D − t > μ D / 4` (and `t < D`), more than the
///   relative 4e-7 by which `sqrt(dx² + dy² + dz²)` can fall short of `D`, so the computed
///   `sqrt(…) ≥ t`, hence `sqrt(…) + c ≥ b` after rounding (rounding is monotonic);
/// - if `t < 0`, `c > b` and the value is at least `c` anyway.
///
/// Lanes whose terms reach 1e30 (which could overflow) get `−∞` and are always evaluated; a NaN
/// test is evaluated too. Candidate `k` (best at the centre) is evaluated first, so the running best
/// starts close to the optimum.
#[derive(Debug)]
struct EvaluateTile<'s> {
    candidates: &'s Candidates,
    k: usize,
    o: Point3,
    px: &'s [f32],
    py: &'s [f32],
    pz: &'s [f32],
    best: &'s mut [f32],
    terms: &'s mut TileTerms,
}

impl WithSimd for EvaluateTile<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let cand = self.candidates;
        let n = cand.len;
        let o = self.o;
        let c0 = distance(&o, &[cand.x[self.k], cand.y[self.k], cand.z[self.k]]) + cand.c[self.k];
        let terms = &mut *self.terms;
        let (gx, gy, gz, gc, q) = (
            &mut terms.gx[..n],
            &mut terms.gy[..n],
            &mut terms.gz[..n],
            &mut terms.gc[..n],
            &mut terms.q[..n],
        );
        let (xs, ys, zs, cs) = (&cand.x[..n], &cand.y[..n], &cand.z[..n], &cand.c[..n]);
        // A straight loop over equal-length slices: it vectorises in this target-feature context.
        for m in 0..n {
            let (yx, yy, yz) = (xs[m] - o[0], ys[m] - o[1], zs[m] - o[2]);
            let y2 = yx * yx + yy * yy + yz * yz;
            let cm = cs[m] - c0;
            let c2 = cm * cm;
            gx[m] = -2.0 * yx;
            gy[m] = -2.0 * yy;
            gz[m] = -2.0 * yz;
            gc[m] = 2.0 * cm;
            let term = y2 * (1.0 - TEST_MARGIN) - c2 * (1.0 + TEST_MARGIN) - 1e-30;
            q[m] = if y2 < TEST_LIMIT && c2 < TEST_LIMIT {
                term
            } else {
                f32::NEG_INFINITY
            };
        }
        let terms = Terms {
            xs,
            ys,
            zs,
            cs,
            gx,
            gy,
            gz,
            gc,
            q,
            k: self.k,
            o,
            c0,
        };
        let (hx, _) = S::as_simd_f32s(self.px);
        let (hy, _) = S::as_simd_f32s(self.py);
        let (hz, _) = S::as_simd_f32s(self.pz);
        let (hb, _) = S::as_mut_simd_f32s(self.best);
        // Four vectors at a time share each candidate's broadcasts (and fit the 32 AVX-512 registers).
        let mut first = 0;
        while first + 4 <= hx.len() {
            evaluate_group::<S, 4>(simd, first, hx, hy, hz, hb, &terms);
            first += 4;
        }
        while first < hx.len() {
            evaluate_group::<S, 1>(simd, first, hx, hy, hz, hb, &terms);
            first += 1;
        }
    }
}

/// The candidates of one tile with their pre-test terms.
struct Terms<'t> {
    xs: &'t [f32],
    ys: &'t [f32],
    zs: &'t [f32],
    cs: &'t [f32],
    gx: &'t [f32],
    gy: &'t [f32],
    gz: &'t [f32],
    gc: &'t [f32],
    q: &'t [f32],
    k: usize,
    o: Point3,
    c0: f32,
}

/// The brute-force loop's value `sqrt(dx² + dy² + dz²) + c`, lane-wise, the same operations in the
/// same order (separate multiplies and adds: no fused multiply-add, which would round differently).
#[inline(always)]
fn exact_value<S: Simd>(simd: S, x: S::f32s, y: S::f32s, z: S::f32s, t: &Terms, m: usize) -> S::f32s {
    let dx = simd.sub_f32s(x, simd.splat_f32s(t.xs[m]));
    let dy = simd.sub_f32s(y, simd.splat_f32s(t.ys[m]));
    let dz = simd.sub_f32s(z, simd.splat_f32s(t.zs[m]));
    let s = simd.add_f32s(
        simd.add_f32s(simd.mul_f32s(dx, dx), simd.mul_f32s(dy, dy)),
        simd.mul_f32s(dz, dz),
    );
    simd.add_f32s(simd.sqrt_f32s(s), simd.splat_f32s(t.cs[m]))
}

/// The per-lane term `|p'|² (1 − μ) − b'² (1 + μ)` of the pre-test (`−∞` where it could overflow).
#[inline(always)]
fn lane_term<S: Simd>(simd: S, p2: S::f32s, bp: S::f32s) -> S::f32s {
    let b2 = simd.mul_f32s(bp, bp);
    let term = simd.sub_f32s(
        simd.mul_f32s(p2, simd.splat_f32s(1.0 - TEST_MARGIN)),
        simd.mul_f32s(b2, simd.splat_f32s(1.0 + TEST_MARGIN)),
    );
    let limit = simd.splat_f32s(TEST_LIMIT);
    let fits = simd.and_m32s(simd.less_than_f32s(p2, limit), simd.less_than_f32s(b2, limit));
    simd.select_f32s(fits, term, simd.splat_f32s(f32::NEG_INFINITY))
}

/// [`EvaluateTile`] for `G` vectors of items starting at vector `first`.
#[inline(always)]
fn evaluate_group<S: Simd, const G: usize>(
    simd: S,
    first: usize,
    hx: &[S::f32s],
    hy: &[S::f32s],
    hz: &[S::f32s],
    hb: &mut [S::f32s],
    t: &Terms,
) {
    let zero = simd.splat_f32s(0.0);
    let (ox, oy, oz) = (
        simd.splat_f32s(t.o[0]),
        simd.splat_f32s(t.o[1]),
        simd.splat_f32s(t.o[2]),
    );
    let c0 = simd.splat_f32s(t.c0);
    let mut qx = [zero; G];
    let mut qy = [zero; G];
    let mut qz = [zero; G];
    let mut p2 = [zero; G];
    let mut b = [zero; G];
    let mut bp = [zero; G];
    let mut a = [zero; G];
    for g in 0..G {
        let (x, y, z) = (hx[first + g], hy[first + g], hz[first + g]);
        qx[g] = simd.sub_f32s(x, ox);
        qy[g] = simd.sub_f32s(y, oy);
        qz[g] = simd.sub_f32s(z, oz);
        p2[g] = simd.mul_add_e_f32s(
            qz[g],
            qz[g],
            simd.mul_add_e_f32s(qy[g], qy[g], simd.mul_f32s(qx[g], qx[g])),
        );
        b[g] = exact_value(simd, x, y, z, t, t.k);
        bp[g] = simd.sub_f32s(b[g], c0);
        a[g] = lane_term(simd, p2[g], bp[g]);
    }
    let every_lane = lane_count_mask::<S>();
    for m in 0..t.q.len() {
        let (gx, gy, gz, gc, neg_q) = (
            simd.splat_f32s(t.gx[m]),
            simd.splat_f32s(t.gy[m]),
            simd.splat_f32s(t.gz[m]),
            simd.splat_f32s(t.gc[m]),
            simd.splat_f32s(-t.q[m]),
        );
        // The tests of all `G` vectors first and one branch for them: nearly every candidate is
        // hopeless on every lane of the group.
        let mut hopeless = [0u32; G];
        let mut all_hopeless = every_lane;
        for g in 0..G {
            // `lane + dot > −q` is `lane + dot + q > 0`, one addition fewer per lane; the margin
            // covers the different rounding.
            let mut test = simd.mul_add_e_f32s(gx, qx[g], a[g]);
            test = simd.mul_add_e_f32s(gy, qy[g], test);
            test = simd.mul_add_e_f32s(gz, qz[g], test);
            test = simd.mul_add_e_f32s(gc, bp[g], test);
            // Lanes where `test > −q`; the others (a NaN test among them) are evaluated.
            hopeless[g] = mask_bits(simd, simd.greater_than_f32s(test, neg_q));
            all_hopeless &= hopeless[g];
        }
        if all_hopeless == every_lane {
            continue;
        }
        for g in 0..G {
            if hopeless[g] != every_lane {
                let v = exact_value(simd, hx[first + g], hy[first + g], hz[first + g], t, m);
                b[g] = simd.select_f32s(simd.less_than_f32s(v, b[g]), v, b[g]);
                bp[g] = simd.sub_f32s(b[g], c0);
                a[g] = lane_term(simd, p2[g], bp[g]);
            }
        }
    }
    hb[first..first + G].copy_from_slice(&b);
}

/// Keeps the sources of `parent` that may be the minimum somewhere in `bbox`; returns the index in
/// `out` of `k`, the best source at the box centre (always kept).
///
/// With `c` the box centre, `h` its half-extents, `r = |h|` and `k` the best source at `c`, write
/// `u = c + δ` and `f(u) = |u − m| − |u − k|`. `|u − m|` is convex, so it is at least
/// `|c − m| + û_m·δ` (`û` the unit vector from the source to `c`); `|u − k|` bends by at most its
/// Hessian `1/|u − k| ≤ 1/(d_k − r)` over the ball, so it is at most `d_k + û_k·δ + r²/2(d_k − r)`.
/// Hence `f(u) − f(c) ≥ −Σ_j |û_m − û_k|_j h_j − r²/2(d_k − r)`, and `m` loses to `k` everywhere in
/// the box when `v_m(c) − v_k(c)` exceeds that; never more than `2r` (`f` changes at most twice as
/// fast as `u`), the only bound when `k` is within `r` of `c`. Sources in nearly the same direction
/// as `k` — the many near-ties that a distance-like cost field produces — are dropped unless they
/// tie at `c` within the box's curvature term, which is second order in its size. On `bench map`'s
/// 320×240 query this leaves 116 candidates per pixel at the leaves; a Lipschitz bound on `f` over
/// the ball (`r·(|û_m − û_k| + 2r/d_m + 2r/d_k)`) left 176, and a plain box bound (slack ≈ 2r for
/// every source) nearly all.
#[derive(Debug)]
struct Prune<'s> {
    parent: &'s Candidates,
    bbox: &'s Aabb,
    out: &'s mut Candidates,
    scratch: &'s mut PruneScratch,
}

impl WithSimd for Prune<'_> {
    type Output = usize;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> usize {
        prune(simd, self.parent, self.bbox, self.out, self.scratch)
    }
}

/// The lanes of `mask` as bits (bit `j` = lane `j`). (Not `Simd::first_true_m32s`: in pulp 0.22 it
/// counts leading zeros of bit masks, which is the wrong end for AVX-512 and scalar masks.)
#[inline(always)]
fn mask_bits<S: Simd>(simd: S, mask: S::m32s) -> u32 {
    let bytes = pulp::bytemuck::bytes_of(&mask);
    #[cfg(target_arch = "x86_64")]
    if let Some(v3) = (&simd as &dyn core::any::Any).downcast_ref::<pulp::x86::V3>()
        && let Ok(words) = <[u8; 32]>::try_from(bytes)
    {
        // AVX2: one instruction gathers the lanes' sign bits.
        return v3.avx._mm256_movemask_ps(pulp::cast(words)) as u32;
    }
    let _ = simd;
    let lanes = S::F32_LANES;
    if bytes.len() * 8 == lanes && bytes.len() == 2 {
        // AVX-512: already a bit mask (read as exactly its two bytes, so the store forwards).
        u32::from(u16::from_le_bytes([bytes[0], bytes[1]]))
    } else {
        // One all-ones or all-zeros element per lane (scalar `bool`).
        let per = bytes.len() / lanes;
        (0..lanes).fold(0, |bits, j| bits | (u32::from(bytes[j * per] != 0) << j))
    }
}

/// [`mask_bits`] of a mask with every lane set.
#[inline(always)]
fn lane_count_mask<S: Simd>() -> u32 {
    (1u32 << S::F32_LANES) - 1
}

#[inline(always)]
fn prune<S: Simd>(
    simd: S,
    parent: &Candidates,
    bbox: &Aabb,
    out: &mut Candidates,
    scratch: &mut PruneScratch,
) -> usize {
    out.len = 0;
    let n = parent.len();
    if n == 0 {
        return 0;
    }
    let lanes = S::F32_LANES;
    // Whole vectors throughout: the arrays are padded, lanes past `n` are masked out.
    let padded = n.next_multiple_of(lanes);
    let c = box_centre(bbox);
    let r = bbox.max_distance_squared(&c).sqrt();
    let (xs, _) = S::as_simd_f32s(&parent.x[..padded]);
    let (ys, _) = S::as_simd_f32s(&parent.y[..padded]);
    let (zs, _) = S::as_simd_f32s(&parent.z[..padded]);
    let (cs, _) = S::as_simd_f32s(&parent.c[..padded]);
    let (distances, _) = S::as_mut_simd_f32s(&mut scratch.distances[..padded]);
    let (values, _) = S::as_mut_simd_f32s(&mut scratch.values[..padded]);
    let iota = crate::simd::lane_numbers(simd);
    let valid = |chunk: usize| {
        let left = (n - chunk * lanes).min(lanes) as f32;
        simd.less_than_f32s(iota, simd.splat_f32s(left))
    };
    let (cx, cy, cz) = (
        simd.splat_f32s(c[0]),
        simd.splat_f32s(c[1]),
        simd.splat_f32s(c[2]),
    );
    let inf = simd.splat_f32s(f32::INFINITY);
    let mut least = inf;
    for i in 0..xs.len() {
        let (dx, dy, dz) = (
            simd.sub_f32s(cx, xs[i]),
            simd.sub_f32s(cy, ys[i]),
            simd.sub_f32s(cz, zs[i]),
        );
        let s = simd.add_f32s(
            simd.add_f32s(simd.mul_f32s(dx, dx), simd.mul_f32s(dy, dy)),
            simd.mul_f32s(dz, dz),
        );
        let d = simd.sqrt_f32s(s);
        let v = simd.select_f32s(valid(i), simd.add_f32s(d, cs[i]), inf);
        distances[i] = d;
        values[i] = v;
        least = simd.select_f32s(simd.less_than_f32s(v, least), v, least);
    }
    let vk = simd.reduce_min_f32s(least);
    let vk_s = simd.splat_f32s(vk);
    let k = (0..values.len())
        .find_map(|i| {
            let bits = mask_bits(simd, simd.equal_f32s(values[i], vk_s));
            (bits != 0).then_some(i * lanes + bits.trailing_zeros() as usize)
        })
        .unwrap_or(0);
    let (kx, ky, kz) = (parent.x[k], parent.y[k], parent.z[k]);
    // The same operations as the vector pass above, so the same value.
    let dk = {
        let (dx, dy, dz) = (c[0] - kx, c[1] - ky, c[2] - kz);
        (dx * dx + dy * dy + dz * dz).sqrt()
    };
    let inv_dk = 1.0 / dk.max(1e-30);
    let unit_k = [(c[0] - kx) * inv_dk, (c[1] - ky) * inv_dk, (c[2] - kz) * inv_dk];
    // Bounds and final values round differently; the margins keep every test conservative.
    let margin = (vk.abs() + r) * 1e-5 + 1e-6;
    let two_r = 2.0 * r;
    let cap = two_r * (1.0 + 1e-4) + 1e-6;
    // `r² / 2(d_k − r)` bounds the bending of `|u − k|` over the ball; with `k` within it (or
    // nearly), only the cap bounds the change.
    let curvature = if dk > r * (1.0 + 1e-4) + 1e-6 {
        r * r / (2.0 * (dk - r))
    } else {
        f32::INFINITY
    };
    let splat = |v: f32| simd.splat_f32s(v);
    let (ukx, uky, ukz) = (splat(unit_k[0]), splat(unit_k[1]), splat(unit_k[2]));
    let (vk_margin, curvature_s, cap_s) = (splat(vk + margin), splat(curvature), splat(cap));
    let half = |j: usize| splat(0.5 * (bbox.max[j] - bbox.min[j]));
    let (hx, hy, hz) = (half(0), half(1), half(2));
    let rounding = splat(r * TURN_SLACK);
    let (one, tiny, hair, micro) = (splat(1.0), splat(1e-30), splat(1.0 + 1e-4), splat(1e-6));
    let keep_bits = &mut scratch.keep_bits[..xs.len()];
    // Masks first, without branches, so that the divider's and square root's latencies overlap
    // across vectors; compaction after.
    for i in 0..xs.len() {
        let d = distances[i];
        // `v − vk − margin` as `v − (vk + margin)`: the bound only loosens by a rounding.
        let slack = simd.sub_f32s(values[i], vk_margin);
        let inv = simd.div_f32s(one, simd.max_f32s(d, tiny));
        let ex = simd.sub_f32s(simd.mul_f32s(simd.sub_f32s(cx, xs[i]), inv), ukx);
        let ey = simd.sub_f32s(simd.mul_f32s(simd.sub_f32s(cy, ys[i]), inv), uky);
        let ez = simd.sub_f32s(simd.mul_f32s(simd.sub_f32s(cz, zs[i]), inv), ukz);
        // The first-order change over the box: `Σ |e_j| h_j`. Unit vectors carry rounding of
        // their own: the bound is widened by an absolute slack on the turn and a relative hair on
        // the whole.
        let linear = simd.mul_add_e_f32s(
            simd.abs_f32s(ez),
            hz,
            simd.mul_add_e_f32s(simd.abs_f32s(ey), hy, simd.mul_f32s(simd.abs_f32s(ex), hx)),
        );
        let change = simd.add_f32s(simd.add_f32s(linear, rounding), curvature_s);
        let bound = simd.add_f32s(simd.mul_f32s(change, hair), micro);
        let bound = simd.select_f32s(simd.less_than_f32s(bound, cap_s), bound, cap_s);
        // `bound > 0`, so the sources that tie or beat `k` at the centre are kept too.
        let kept = simd.less_than_or_equal_f32s(slack, bound);
        keep_bits[i] = mask_bits(simd, simd.and_m32s(kept, valid(i))) as u16;
    }
    let w = compact(simd, parent, n, keep_bits, out);
    // `k` is kept (its slack is −margin): its place is the number kept before it.
    let (kc, kl) = (k / lanes, k % lanes);
    let before: u32 = keep_bits[..kc].iter().map(|b| b.count_ones()).sum();
    let k_out = (before + (u32::from(keep_bits[kc]) & ((1u32 << kl) - 1)).count_ones()) as usize;
    out.len = w;
    k_out
}

/// Copies the sources of `parent` whose bit is set in `keep_bits` (one `u16` per vector) to the
/// front of `out`; returns how many. `out`'s arrays have [`PAD`] spare elements, so whole vectors
/// may be written past the last kept source.
#[inline(always)]
fn compact<S: Simd>(
    simd: S,
    parent: &Candidates,
    n: usize,
    keep_bits: &[u16],
    out: &mut Candidates,
) -> usize {
    let lanes = S::F32_LANES;
    let mut w = 0usize;
    #[cfg(target_arch = "x86_64")]
    if let Some(v4) = (&simd as &dyn core::any::Any).downcast_ref::<pulp::x86::V4>() {
        // AVX-512 compresses a vector by its mask in one instruction.
        let columns: [(&[f32], &mut [f32]); 4] = [
            (&parent.x, &mut out.x),
            (&parent.y, &mut out.y),
            (&parent.z, &mut out.z),
            (&parent.c, &mut out.c),
        ];
        for (from, to) in columns {
            let mut w_col = 0usize;
            for (chunk, &bits) in from.chunks_exact(PAD).zip(keep_bits) {
                let chunk = <[f32; PAD]>::try_from(chunk).unwrap_or([0.0; PAD]);
                let v: core::arch::x86_64::__m512 = pulp::cast(chunk);
                let packed: [f32; PAD] = pulp::cast(v4.avx512f._mm512_maskz_compress_ps(bits, v));
                to[w_col..w_col + PAD].copy_from_slice(&packed);
                w_col += bits.count_ones() as usize;
            }
            w = w_col;
        }
        return w;
    }
    #[cfg(target_arch = "x86_64")]
    if let Some(v3) = (&simd as &dyn core::any::Any).downcast_ref::<pulp::x86::V3>() {
        // AVX2 has no compress: a permutation looked up by the 8-bit mask moves the kept lanes to
        // the front, and the whole vector is stored (the arrays have spare room past the end).
        use core::arch::x86_64::{__m256, __m256i};
        let lanes_of = |from: &[f32], i: usize| -> __m256 {
            pulp::cast(<[f32; 8]>::try_from(&from[8 * i..8 * i + 8]).unwrap_or([0.0; 8]))
        };
        for (i, &bits) in keep_bits.iter().enumerate() {
            let bits = usize::from(bits & 0xff);
            let order: __m256i = pulp::cast(COMPRESS_8[bits]);
            for (from, to) in [
                (&parent.x, &mut out.x),
                (&parent.y, &mut out.y),
                (&parent.z, &mut out.z),
                (&parent.c, &mut out.c),
            ] {
                let packed: [f32; 8] = pulp::cast(v3.avx2._mm256_permutevar8x32_ps(lanes_of(from, i), order));
                to[w..w + 8].copy_from_slice(&packed);
            }
            w += bits.count_ones() as usize;
        }
        return w;
    }
    let (ox, oy, oz, oc) = (&mut out.x[..n], &mut out.y[..n], &mut out.z[..n], &mut out.c[..n]);
    let (px, py, pz, pc) = (&parent.x[..n], &parent.y[..n], &parent.z[..n], &parent.c[..n]);
    for (i, &bits) in keep_bits.iter().enumerate() {
        let mut bits = u32::from(bits);
        while bits != 0 {
            let j = i * lanes + bits.trailing_zeros() as usize;
            bits &= bits - 1;
            (ox[w], oy[w], oz[w], oc[w]) = (px[j], py[j], pz[j], pc[j]);
            w += 1;
        }
    }
    w
}

/// For each 8-bit lane mask, the indices of its set lanes in order, then zeros: the permutation
/// that packs the kept lanes of an AVX2 vector to its front.
const COMPRESS_8: [[u32; 8]; 256] = {
    let mut table = [[0u32; 8]; 256];
    let mut bits = 0;
    while bits < 256 {
        let (mut lane, mut w) = (0, 0);
        while lane < 8 {
            if bits & (1 << lane) != 0 {
                table[bits][w] = lane as u32;
                w += 1;
            }
            lane += 1;
        }
        bits += 1;
    }
    table
};

/// Absolute allowance for the rounding of the unit vectors' difference in [`prune`]: each component
/// of a unit vector is within a few ulps (a division or square root and a product), so their
/// difference's length within about 1e-6; ten times that.
const TURN_SLACK: f32 = 1e-5;

/// Reused buffers of [`prune`], as long as the full source set (plus padding).
#[derive(Debug, Default)]
struct PruneScratch {
    distances: Vec<f32>,
    values: Vec<f32>,
    /// The kept lanes of each vector, as bits.
    keep_bits: Vec<u16>,
}

impl PruneScratch {
    fn with_capacity(n: usize) -> Self {
        Self {
            distances: vec![0.0; n + PAD],
            values: vec![0.0; n + PAD],
            keep_bits: vec![0; n + PAD],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::costmap::{
        WayPixelCostmap, dense_costmap, dense_costmap_brute_force, dense_costmap_with, min_plus_distance_at,
        min_plus_distance_at_with,
    };
    use crate::graph::{BuildOptions, PixelMap};
    use crate::synthetic::{SceneSpec, synthetic_teach_run};
    use proptest::prelude::*;

    /// Random pointmaps with smooth surfaces, depth jumps and invalid pixels; random sources.
    fn pointmap_and_sources() -> impl Strategy<Value = (Pointmap, Vec<Point3>, Vec<f32>)> {
        (1u32..40, 1u32..30, any::<u64>(), 0usize..80).prop_map(|(w, h, seed, m)| {
            let mut rng = crate::rng::SplitMix64::new(seed);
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
        /// Every instruction set this CPU runs (scalar, AVX2, AVX-512) gives brute force's bits.
        #[test]
        fn every_simd_path_equals_brute_force((pm, points, costs) in pointmap_and_sources(), pick in any::<u64>()) {
            let sources = CostSources::new(&points, &costs);
            let slow = dense_costmap_brute_force(&pm, &sources);
            let mut rng = crate::rng::SplitMix64::new(pick);
            let size = pm.size();
            let pixels: Vec<Pixel> = (0..rng.below(50))
                .map(|_| Pixel::new(rng.below(size.width as usize + 2) as u32, rng.below(size.height as usize) as u32))
                .collect();
            for path in SimdPath::available() {
                let fast = dense_costmap_with(&pm, &sources, path);
                prop_assert_eq!(fast.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>(),
                                slow.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>(), "{:?}", path);
                let sparse = min_plus_distance_at_with(&pm, &pixels, &sources, path);
                for (px, c) in pixels.iter().zip(sparse) {
                    prop_assert_eq!(c.to_bits(), slow.at(*px).to_bits(), "{:?}", path);
                }
            }
        }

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
            let mut rng = crate::rng::SplitMix64::new(pick);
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

    /// Corner `i` of a box (bit `j` of `i`: the maximum along axis `j`).
    fn corner(bbox: &Aabb, i: usize) -> Point3 {
        let pick = |j: usize| if i >> j & 1 == 0 { bbox.min[j] } else { bbox.max[j] };
        [pick(0), pick(1), pick(2)]
    }

    /// A box (some of them flat or a point) and sources: scattered ones with random costs and,
    /// mostly, a distance field from a goal (`c = |m − g|`, jittered by a few ulps), whose sources
    /// near each line to the goal nearly tie everywhere: the case the pruning bound is tightest on.
    fn box_and_sources() -> impl Strategy<Value = (Aabb, Vec<Point3>, Vec<f32>, u64)> {
        (any::<u64>(), 1usize..400).prop_map(|(seed, m)| {
            let mut rng = crate::rng::SplitMix64::new(seed);
            let scale = [0.01, 1.0, 100.0][rng.below(3)];
            let centre = [rng.unit() * scale, rng.unit() * scale, rng.unit() * scale];
            let mut half = [0.0f32; 3];
            for h in &mut half {
                *h = match rng.below(4) {
                    0 => 0.0,
                    1 => 1e-3 * scale * rng.unit(),
                    _ => 0.2 * scale * rng.unit(),
                };
            }
            let bbox = Aabb {
                min: [centre[0] - half[0], centre[1] - half[1], centre[2] - half[2]],
                max: [centre[0] + half[0], centre[1] + half[1], centre[2] + half[2]],
            };
            let goal = [
                centre[0] + (rng.unit() - 0.5) * 20.0 * scale,
                centre[1] + (rng.unit() - 0.5) * 20.0 * scale,
                centre[2] + (rng.unit() - 0.5) * 20.0 * scale,
            ];
            let mut points = Vec::new();
            let mut costs = Vec::new();
            for _ in 0..m {
                if rng.below(4) == 0 {
                    let p = [
                        centre[0] + (rng.unit() - 0.5) * 4.0 * scale,
                        centre[1] + (rng.unit() - 0.5) * 4.0 * scale,
                        centre[2] + (rng.unit() - 0.5) * 4.0 * scale,
                    ];
                    points.push(p);
                    costs.push(rng.unit() * 3.0 * scale);
                } else {
                    // Between the box and the goal, near or on the lines that join them: from a
                    // corner, the centre or a random point (some of the test's samples).
                    let t = rng.unit();
                    let from = match rng.below(3) {
                        0 => corner(&bbox, rng.below(8)),
                        1 => centre,
                        _ => [
                            centre[0] + (rng.unit() - 0.5) * 2.0 * half[0],
                            centre[1] + (rng.unit() - 0.5) * 2.0 * half[1],
                            centre[2] + (rng.unit() - 0.5) * 2.0 * half[2],
                        ],
                    };
                    let wobble = [0.0, 1e-5, 1e-3][rng.below(3)] * scale * (rng.unit() - 0.5);
                    let p = [
                        from[0] + t * (goal[0] - from[0]) + wobble,
                        from[1] + t * (goal[1] - from[1]),
                        from[2] + t * (goal[2] - from[2]),
                    ];
                    let c = distance(&p, &goal);
                    let ulps = rng.below(9) as i32 - 4;
                    costs.push(f32::from_bits((c.to_bits() as i32 + ulps).max(0) as u32));
                    points.push(p);
                }
            }
            (bbox, points, costs, rng.next_u64())
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        /// The pruning is sound: everywhere in the box (its corners, its centre, random points), the
        /// least value over the kept sources is the least over all of them, bit for bit, on every
        /// instruction set.
        #[test]
        fn pruning_keeps_the_minimum_everywhere_in_the_box((bbox, points, costs, seed) in box_and_sources()) {
            let sources = CostSources::new(&points, &costs);
            let all = Workspace::new(&sources, 0);
            let mut rng = crate::rng::SplitMix64::new(seed);
            let mut samples: Vec<Point3> = (0..8).map(|i| corner(&bbox, i)).collect();
            samples.push(box_centre(&bbox));
            for _ in 0..200 {
                let lerp = |j: usize, t: f32| bbox.min[j] + t * (bbox.max[j] - bbox.min[j]);
                samples.push([lerp(0, rng.unit()), lerp(1, rng.unit()), lerp(2, rng.unit())]);
            }
            let least = |c: &Candidates, u: &Point3| {
                (0..c.len()).fold(f32::INFINITY, |best, m| {
                    best.min(distance(u, &[c.x[m], c.y[m], c.z[m]]) + c.c[m])
                })
            };
            for path in SimdPath::available() {
                let mut out = Candidates::with_capacity(sources.len());
                let mut scratch = PruneScratch::with_capacity(sources.len());
                let k = path.dispatch(Prune { parent: &all.levels[0], bbox: &bbox, out: &mut out, scratch: &mut scratch });
                prop_assert!(k < out.len().max(1));
                for u in &samples {
                    prop_assert_eq!(least(&out, u).to_bits(), least(&all.levels[0], u).to_bits(),
                        "{:?} at {:?}: kept {} of {}", path, u, out.len(), sources.len());
                }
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

    /// A realistic query large enough for the parallel bands, on every instruction set; the second
    /// size leaves partial tiles at the right and bottom edges (and so at a band's last pixel row).
    #[test]
    fn every_simd_path_equals_brute_force_on_a_costed_query() {
        let scene = synthetic_teach_run(&SceneSpec::small(12));
        let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
        let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[11])).unwrap();
        for size in [ImageSize::new(192, 128), ImageSize::new(197, 131)] {
            assert!(size.pixel_count() >= PARALLEL_ITEMS);
            let (query, sources) = crate::synthetic::costed_query(&scene, &map, &costs, size, 6, 600);
            assert!(sources.len() > 100);
            let slow = dense_costmap_brute_force(&query.pointmap, &sources);
            assert!(slow.costs.iter().filter(|c| c.is_finite()).count() > size.pixel_count() / 2);
            for path in SimdPath::available() {
                let fast = dense_costmap_with(&query.pointmap, &sources, path);
                let bits = |m: &WayPixelCostmap| m.costs.iter().map(|c| c.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&fast), bits(&slow), "{size:?} {path:?}");
            }
        }
    }
}
