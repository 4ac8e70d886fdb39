//! Edges of the 3D Delaunay tetrahedralisation of one frame's point cloud.
//!
//! **Method.** Incremental Bowyer–Watson insertion into a tetrahedralisation of the whole 3-sphere:
//! besides the finite tetrahedra, every convex-hull triangle carries one *infinite* tetrahedron
//! joined to a symbolic vertex at infinity, so no enclosing box is needed and every hull edge is
//! present. Points are inserted in a biased randomised order (BRIO: rounds of doubling size, each
//! sorted along a 3D Hilbert curve, alternate rounds reversed) and located by a visibility walk from
//! the most recently created tetrahedron; the conflict region is grown by a search over neighbours
//! and re-filled with the star of new tetrahedra around the point. All predicates are exact, on the
//! exact `f64` images of the `f32` input: a floating-point evaluation with a proven error bound
//! decides almost always, and otherwise Shewchuk's adaptive `orient3d` / `insphere` (`robust` crate)
//! do (or the floating-point value itself, when small integer coordinates make it exact).
//!
//! **Degeneracies.**
//! - Cospherical ties (`insphere == 0`) are broken by symbolic perturbation of the lifting
//!   `|p|²`: distinct point `k` (numbered in order of first appearance in the input) is lifted by
//!   `ε^(N-k)`, `0 < ε ≪ 1`. The result is the Delaunay triangulation of the perturbed points: a
//!   valid triangulation of the original points, every tetrahedron of which has a circumsphere with
//!   no point strictly inside; it is unique for a given input, whatever the insertion order.
//! - A point exactly on the plane of a hull triangle conflicts with that triangle's infinite
//!   tetrahedron iff it conflicts with the finite tetrahedron behind it (the exact in-circle test in
//!   that plane, with the same perturbation), so coplanar hull facets are triangulated consistently.
//! - Exact duplicates (equal coordinates, `-0.0 == 0.0`) are triangulated once, through their first
//!   copy (lowest index); every later copy gets exactly one edge, to that first copy.
//! - All distinct points exactly coplanar (this includes exactly 3 non-collinear points): an
//!   auxiliary apex off that plane is added and dropped from the output. The edges are then those of
//!   the exact 2D Delaunay triangulation *within the points' own plane* (its own metric, not an axis
//!   projection; for exactly coplanar points this plane is the best-fit plane), with cocircular ties
//!   broken by the same perturbation.
//! - All distinct points exactly collinear (this includes 2 points): a chain joining consecutive
//!   points along the line.
//! - Non-finite points are ignored (they get no edge). Inputs of more than 2^28 points give no edges.
//! - Should an internal consistency check ever fail (not expected with exact predicates), the
//!   Euclidean minimum spanning tree (Prim, O(n²)) is returned instead, so the result stays connected.

use crate::geometry::Point3;
use crate::rng::SplitMix64;
use robust::{Coord, Coord3D, insphere, orient2d, orient3d};

/// Vertex id of the symbolic vertex at infinity.
const INF: u32 = u32::MAX;
/// "No cell".
const NO_CELL: u32 = u32::MAX;
/// Largest input accepted (cell ids and conflict stamps must fit in `u32`).
const MAX_POINTS: usize = 1 << 28;
const _: () = assert!(MAX_POINTS < 1 << 29, "insertion stamps must fit in 29 bits");
/// BRIO: the first round holds at most this many points.
const FIRST_ROUND: usize = 32;
/// Most bits per axis of the Hilbert key.
const HILBERT_BITS: u32 = 10;

/// Unique undirected edges (i < j, sorted ascending) of the 3D Delaunay tetrahedralisation of `points`.
/// Degenerate inputs still give a connected edge set over all distinct points:
/// fewer than 4 points or all points coplanar/collinear -> fall back to the 2D Delaunay triangulation in the
/// best-fit plane / a chain along the line; exact duplicate points are joined
/// to their first copy by one edge (distance 0). Never panics, never loops forever, on any finite input.
///
/// Precisely (see the module documentation): cospherical ties are broken by a symbolic perturbation,
/// so the result is one valid Delaunay triangulation, the same whatever the order of insertion. It
/// contains every edge whose endpoints lie on a sphere with no other point inside or on it (such an
/// edge is in every Delaunay triangulation), in particular every Euclidean MST edge. Exactly coplanar
/// points (3 non-collinear points included) give the exact 2D Delaunay triangulation within their
/// common plane, exactly collinear points (2 included) a chain in order along their line; non-finite
/// points get no edge.
pub fn delaunay_edges(points: &[Point3]) -> Vec<(u32, u32)> {
    if points.len() > MAX_POINTS {
        return Vec::new();
    }
    let prep = Prepared::new(points);
    let built = build(&prep.coords);
    assemble(&prep, built, points.len())
}

/// The output edge list of `points.len() == n` points from their distinct points and what was built.
fn assemble(prep: &Prepared, built: Built, n: usize) -> Vec<(u32, u32)> {
    let mut pairs: Vec<(u32, u32)> = prep.dup_edges.clone();
    let orig = |i: u32| prep.orig[i as usize];
    match built {
        Built::Nothing => {}
        Built::Chain(chain) => pairs.extend(chain.windows(2).map(|w| (orig(w[0]), orig(w[1])))),
        Built::Tetrahedra(tri) => tri.edge_pairs(prep.coords.len() as u32, &prep.orig, &mut pairs),
        Built::Failed => pairs.extend(
            prim_mst(&prep.coords)
                .into_iter()
                .map(|(a, b)| (orig(a), orig(b))),
        ),
    }
    sorted_unique(pairs, n)
}

/// Sorts undirected edges over `n` vertices as `(low, high)` and drops repeats: a counting sort on
/// the low end, then per bucket a marker pass that keeps first occurrences and a small sort.
fn sorted_unique(pairs: Vec<(u32, u32)>, n: usize) -> Vec<(u32, u32)> {
    let mut start = vec![0u32; n + 1];
    for &(a, b) in &pairs {
        start[a.min(b) as usize + 1] += 1;
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut highs = vec![0u32; pairs.len()];
    for &(a, b) in &pairs {
        let slot = &mut fill[a.min(b) as usize];
        highs[*slot as usize] = a.max(b);
        *slot += 1;
    }
    drop(pairs);
    let mut seen = vec![u32::MAX; n];
    let mut out = Vec::with_capacity(highs.len() / 2 + 1);
    for lo in 0..n {
        let bucket = &mut highs[start[lo] as usize..start[lo + 1] as usize];
        let mut kept = 0;
        for x in 0..bucket.len() {
            let hi = bucket[x];
            bucket[kept] = hi;
            kept += usize::from(seen[hi as usize] != lo as u32);
            seen[hi as usize] = lo as u32;
        }
        let unique = &mut bucket[..kept];
        unique.sort_unstable();
        out.extend(unique.iter().map(|&hi| (lo as u32, hi)));
    }
    out
}

/// Key of an undirected edge: smaller index in the high half.
#[inline]
fn edge_key(a: u32, b: u32) -> u64 {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    (u64::from(lo) << 32) | u64::from(hi)
}

/// The distinct finite input points, numbered in order of first appearance.
struct Prepared {
    /// Coordinates of distinct point `k` (exact `f64` images, `-0.0` normalised to `0.0`).
    coords: Vec<[f64; 3]>,
    /// Input index of the first copy of distinct point `k`; increasing in `k`.
    orig: Vec<u32>,
    /// `(first copy, later copy)` for every exact duplicate.
    dup_edges: Vec<(u32, u32)>,
}

impl Prepared {
    fn new(points: &[Point3]) -> Self {
        // Adding +0.0 turns -0.0 into +0.0, so equal values compare equal under `total_cmp`.
        let norm = |p: &Point3| [p[0] + 0.0, p[1] + 0.0, p[2] + 0.0];
        let mut idx: Vec<u32> = (0..points.len() as u32)
            .filter(|&i| points[i as usize].iter().all(|c| c.is_finite()))
            .collect();
        idx.sort_unstable_by(|&a, &b| {
            let (pa, pb) = (norm(&points[a as usize]), norm(&points[b as usize]));
            pa[0]
                .total_cmp(&pb[0])
                .then(pa[1].total_cmp(&pb[1]))
                .then(pa[2].total_cmp(&pb[2]))
                .then(a.cmp(&b))
        });
        let mut orig = Vec::with_capacity(idx.len());
        let mut dup_edges = Vec::new();
        let mut k = 0;
        while k < idx.len() {
            let first = idx[k];
            let p = norm(&points[first as usize]);
            let mut e = k + 1;
            while e < idx.len() && norm(&points[idx[e] as usize]) == p {
                dup_edges.push((first, idx[e]));
                e += 1;
            }
            orig.push(first);
            k = e;
        }
        orig.sort_unstable();
        let coords = orig
            .iter()
            .map(|&i| {
                let p = norm(&points[i as usize]);
                [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]
            })
            .collect();
        Self {
            coords,
            orig,
            dup_edges,
        }
    }
}

#[inline]
fn c3(p: &[f64; 3]) -> Coord3D<f64> {
    Coord3D {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

/// Exact test: are the three points on one line?
fn collinear(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3]) -> bool {
    // The cross product (b - a) × (c - a) vanishes iff all three coordinate-plane projections are
    // degenerate; each component is exactly one 2D orientation.
    let proj = |p: &[f64; 3], i: usize, j: usize| Coord { x: p[i], y: p[j] };
    [(0, 1), (1, 2), (2, 0)]
        .iter()
        .all(|&(i, j)| orient2d(proj(a, i, j), proj(b, i, j), proj(c, i, j)) == 0.0)
}

/// What [`build`] produced for the distinct points.
enum Built {
    /// Fewer than two distinct points.
    Nothing,
    /// Collinear points: distinct-point ids in order along the line.
    Chain(Vec<u32>),
    Tetrahedra(Box<Triangulation>),
    /// An internal consistency check failed.
    Failed,
}

/// Triangulates the distinct points `coords` (see the module documentation for the degenerate cases).
fn build(coords: &[[f64; 3]]) -> Built {
    build_with(coords, LOCAL_VERTICES, None)
}

/// [`build`], linking cavities of at most `local_limit` boundary vertices by
/// [`Triangulation::link_local`], and inserting in `order` if given (tests use both to exercise the
/// hashed fallback and the independence of the result from the insertion order).
fn build_with(coords: &[[f64; 3]], local_limit: usize, order: Option<Vec<u32>>) -> Built {
    let m = coords.len();
    if m < 2 {
        return Built::Nothing;
    }
    let order = order.unwrap_or_else(|| insertion_order(coords));
    let (a, b) = (order[0], order[1]);
    let (pa, pb) = (&coords[a as usize], &coords[b as usize]);
    let Some(c) = order
        .iter()
        .copied()
        .find(|&c| !collinear(pa, pb, &coords[c as usize]))
    else {
        // Collinear: lexicographic order is monotone along a line.
        let mut chain: Vec<u32> = (0..m as u32).collect();
        chain.sort_unstable_by(|&i, &j| {
            let (p, q) = (&coords[i as usize], &coords[j as usize]);
            p[0].total_cmp(&q[0])
                .then(p[1].total_cmp(&q[1]))
                .then(p[2].total_cmp(&q[2]))
        });
        return Built::Chain(chain);
    };
    let pc = &coords[c as usize];
    let d = order
        .iter()
        .copied()
        .find(|&d| orient3d(c3(pa), c3(pb), c3(pc), c3(&coords[d as usize])) != 0.0);
    let mut pts = coords.to_vec();
    let d = match d {
        Some(d) => d,
        None => {
            // Coplanar: add an apex off the plane; it gets the highest id (and perturbation rank).
            let Some(apex) = apex_off_plane(coords, pa, pb, pc) else {
                return Built::Failed;
            };
            pts.push(apex);
            m as u32
        }
    };
    let Some(mut tri) = Triangulation::new(pts, [a, b, c, d], 8 * m + 16) else {
        return Built::Failed;
    };
    tri.local_limit = local_limit.min(LOCAL_VERTICES) as u64;
    for &p in &order {
        if p != a && p != b && p != c && p != d && !tri.insert(p) {
            return Built::Failed;
        }
    }
    Built::Tetrahedra(Box::new(tri))
}

/// Per-axis minimum and maximum of the coordinates.
fn bounding_box(coords: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in coords {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    (lo, hi)
}

/// A point strictly off the plane through the non-collinear `a`, `b`, `c` (all of `coords` lie on it).
fn apex_off_plane(coords: &[[f64; 3]], a: &[f64; 3], b: &[f64; 3], c: &[f64; 3]) -> Option<[f64; 3]> {
    let (lo, hi) = bounding_box(coords);
    // At about the points' own scale from them (the exact predicates do not care, but the filters
    // decide more often for well-shaped tetrahedra).
    let extent = (0..3).map(|i| hi[i] - lo[i]).fold(0.0f64, f64::max);
    let extent = if extent > 0.0 { extent } else { 1.0 };
    let centre = [
        (lo[0] + hi[0]) * 0.5,
        (lo[1] + hi[1]) * 0.5,
        (lo[2] + hi[2]) * 0.5,
    ];
    // Along the axis most nearly normal to the plane (largest exact |orient3d|).
    let mut best: Option<([f64; 3], f64)> = None;
    for axis in 0..3 {
        let mut q = centre;
        q[axis] += extent;
        let o = orient3d(c3(a), c3(b), c3(c), c3(&q)).abs();
        if o > 0.0 && o.is_finite() && best.is_none_or(|(_, bo)| o > bo) {
            best = Some((q, o));
        }
    }
    best.map(|(q, _)| q)
}

/// BRIO insertion order: a deterministic shuffle cut into rounds of doubling size, each round sorted
/// along a Hilbert curve (every other round reversed, so that consecutive rounds join up).
fn insertion_order(coords: &[[f64; 3]]) -> Vec<u32> {
    let m = coords.len();
    let (lo, hi) = bounding_box(coords);
    let extent = (0..3).map(|i| hi[i] - lo[i]).fold(0.0f64, f64::max);
    // About 16 cells per point along each axis (m^(1/3) points per axis), at most 10 bits so that a
    // key and a point id pack into one u64.
    let bits = ((usize::BITS - m.leading_zeros()).div_ceil(3) + 4).clamp(4, HILBERT_BITS);
    let cells = f64::from((1u32 << bits) - 1);
    let scale = if extent > 0.0 && extent.is_finite() {
        cells / extent
    } else {
        0.0
    };
    let mut keyed: Vec<u64> = coords
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let q = [0, 1, 2].map(|k| ((p[k] - lo[k]) * scale).clamp(0.0, cells) as u32);
            (hilbert_key(q, bits) << 32) | i as u64
        })
        .collect();

    let mut rng = SplitMix64::new(0x9E37_79B9_7F4A_7C15);
    for i in (1..m).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        keyed.swap(i, j);
    }
    let mut bounds = Vec::new();
    let mut end = m;
    while end > FIRST_ROUND {
        bounds.push((end / 2, end));
        end /= 2;
    }
    bounds.push((0, end));
    for (round, &(s, e)) in bounds.iter().rev().enumerate() {
        let slice = &mut keyed[s..e];
        slice.sort_unstable();
        if round % 2 == 1 {
            slice.reverse();
        }
    }
    keyed.into_iter().map(|k| k as u32).collect()
}

/// Position along the 3D Hilbert curve of the cell `x` (each coordinate `< 2^bits`, `bits <= 21`),
/// by Skilling's transpose formulation ("Programming the Hilbert curve", 2004).
fn hilbert_key(mut x: [u32; 3], bits: u32) -> u64 {
    let top = 1u32 << (bits - 1);
    let mut q = top;
    while q > 1 {
        let p = q - 1;
        for i in 0..3 {
            // Bit q of x[i] set: invert the low bits of x[0]; clear: exchange them with x[i]'s.
            let set = 0u32.wrapping_sub(u32::from(x[i] & q != 0));
            let t = (x[0] ^ x[i]) & p & !set;
            x[0] ^= (p & set) ^ t;
            x[i] ^= t;
        }
        q >>= 1;
    }
    x[1] ^= x[0];
    x[2] ^= x[1];
    let mut t = 0;
    q = top;
    while q > 1 {
        if x[2] & q != 0 {
            t ^= q - 1;
        }
        q >>= 1;
    }
    for v in &mut x {
        *v ^= t;
    }
    let mut key = 0u64;
    for bit in (0..bits).rev() {
        for v in &x {
            key = (key << 1) | u64::from((v >> bit) & 1);
        }
    }
    key
}

/// `f64::EPSILON / 2`, the unit roundoff.
const UNIT: f64 = f64::EPSILON / 2.0;
/// Error bound of [`orient_sign`]'s floating-point determinant relative to `M³`, `M` the largest
/// coordinate difference: each of its monomials suffers at most 8 roundings and their absolute
/// values sum to at most `6 M³` (bound `48 u M³`, rounded up for the rounding of `M³` itself).
const ORIENT_BOUND: f64 = 50.0 * UNIT;
/// Same for [`insphere_sign`]: at most 16 roundings per monomial, absolute values summing to at most
/// `72 M⁵` (bound `1152 u M⁵`, rounded up).
const INSPHERE_BOUND: f64 = 1160.0 * UNIT;

/// `orient3d(a, b, c, d)` up to a positive factor (exact sign; zero iff coplanar): a semi-static
/// floating-point filter, falling back to the exact adaptive predicate when it cannot decide.
#[inline]
fn orient_sign(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3], d: &[f64; 3]) -> f64 {
    let (ax, ay, az) = (a[0] - d[0], a[1] - d[1], a[2] - d[2]);
    let (bx, by, bz) = (b[0] - d[0], b[1] - d[1], b[2] - d[2]);
    let (cx, cy, cz) = (c[0] - d[0], c[1] - d[1], c[2] - d[2]);
    let det = ax * (by * cz - bz * cy) + bx * (cy * az - cz * ay) + cx * (ay * bz - az * by);
    let m = ax
        .abs()
        .max(ay.abs())
        .max(az.abs())
        .max(bx.abs())
        .max(by.abs())
        .max(bz.abs());
    let m = m.max(cx.abs()).max(cy.abs()).max(cz.abs());
    let bound = ORIENT_BOUND * (m * m * m);
    if det > bound || -det > bound {
        det
    } else {
        orient_exact(a, b, c, d, det)
    }
}

/// The 3×3 minors of the insphere determinant of four points relative to the query point:
/// `det = |d|²·abc − |c|²·dab + |b|²·cda − |a|²·bcd`. One expansion, shared by the tests' filtered
/// reference predicate and the per-cell conflict test, so both round identically.
#[inline]
fn lifted_minors(a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) -> [f64; 4] {
    let ([ax, ay, az], [bx, by, bz], [cx, cy, cz], [dx, dy, dz]) = (a, b, c, d);
    let ab = ax * by - bx * ay;
    let bc = bx * cy - cx * by;
    let cd = cx * dy - dx * cy;
    let da = dx * ay - ax * dy;
    let ac = ax * cy - cx * ay;
    let bd = bx * dy - dx * by;
    [
        az * bc - bz * ac + cz * ab,
        bz * cd - cz * bd + dz * bc,
        cz * da + dz * ac + az * cd,
        dz * ab + az * bd + bz * da,
    ]
}

/// `insphere(a, b, c, d, e)` up to a positive factor (exact sign: positive iff `e` is strictly
/// inside the sphere through the positively oriented `a, b, c, d`), filtered like [`orient_sign`].
#[cfg(test)]
fn insphere_sign(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3], d: &[f64; 3], e: &[f64; 3]) -> f64 {
    let (ax, ay, az) = (a[0] - e[0], a[1] - e[1], a[2] - e[2]);
    let (bx, by, bz) = (b[0] - e[0], b[1] - e[1], b[2] - e[2]);
    let (cx, cy, cz) = (c[0] - e[0], c[1] - e[1], c[2] - e[2]);
    let (dx, dy, dz) = (d[0] - e[0], d[1] - e[1], d[2] - e[2]);
    let [abc, bcd, cda, dab] = lifted_minors([ax, ay, az], [bx, by, bz], [cx, cy, cz], [dx, dy, dz]);
    let al = ax * ax + ay * ay + az * az;
    let bl = bx * bx + by * by + bz * bz;
    let cl = cx * cx + cy * cy + cz * cz;
    let dl = dx * dx + dy * dy + dz * dz;
    let det = (dl * abc - cl * dab) + (bl * cda - al * bcd);
    let m = ax
        .abs()
        .max(ay.abs())
        .max(az.abs())
        .max(bx.abs())
        .max(by.abs())
        .max(bz.abs());
    let m = m
        .max(cx.abs())
        .max(cy.abs())
        .max(cz.abs())
        .max(dx.abs())
        .max(dy.abs())
        .max(dz.abs());
    let m2 = m * m;
    let bound = INSPHERE_BOUND * (m2 * m2 * m);
    if det > bound || -det > bound {
        det
    } else {
        insphere_exact(a, b, c, d, e, det)
    }
}

/// Exact `orient3d(a, b, c, d)` where the filter could not decide on its floating-point value
/// `det`. That value is exact when every coordinate is an integer of magnitude at most 2^15 (all
/// differences, products and sums are then integers below 2^53), as on lattice inputs; otherwise
/// Shewchuk's adaptive predicate decides. Kept out of line: random inputs almost never get here.
#[cold]
#[inline(never)]
fn orient_exact(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3], d: &[f64; 3], det: f64) -> f64 {
    if small_integers(&[a, b, c, d], 32768.0) {
        det
    } else {
        orient3d(c3(a), c3(b), c3(c), c3(d))
    }
}

/// Whether every coordinate of `pts` is an integer of magnitude at most `limit` (`<= 2^31`).
fn small_integers(pts: &[&[f64; 3]], limit: f64) -> bool {
    pts.iter()
        .all(|p| p.iter().all(|&x| x.abs() <= limit && f64::from(x as i32) == x))
}

/// As [`orient_exact`] for `insphere(a, b, c, d, e)`, whose floating-point value `det` is exact for
/// integer coordinates of magnitude at most 256 (differences at most 2^9, every intermediate value
/// below 2^52).
#[cold]
#[inline(never)]
fn insphere_exact(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3], d: &[f64; 3], e: &[f64; 3], det: f64) -> f64 {
    if small_integers(&[a, b, c, d, e], 256.0) {
        det
    } else {
        insphere(c3(a), c3(b), c3(c), c3(d), c3(e))
    }
}

/// A face of the conflict region: face `i` of the conflict cell `cell`, with the non-conflict cell
/// `outside` beyond it, where it is face `k`.
#[derive(Clone, Copy)]
struct BoundaryFace {
    cell: u32,
    outside: u32,
    i: u8,
    k: u8,
}

/// One tetrahedron: `v` its vertices, `n[i]` the neighbour across the face opposite `v[i]`.
#[derive(Clone, Copy)]
struct Cell {
    v: [u32; 4],
    n: [u32; 4],
}

/// A vertex relative to the point being inserted: `d` the difference, `lift = |d|²`,
/// `m = max |d_i|`; valid while `stamp` is the current insertion's.
#[derive(Clone, Copy, Default)]
struct Rel {
    d: [f64; 3],
    lift: f64,
    m: f64,
    stamp: u32,
}

/// A slot of the face-matching hash table used by [`Triangulation::link_hashed`]: `tag` is
/// `stamp << 3 | paired << 2 | face`, and the slot is empty unless `stamp` is the current
/// insertion's.
#[derive(Clone, Copy, Default)]
struct LinkSlot {
    key: u64,
    cell: u32,
    tag: u32,
}

/// A tetrahedralisation of the 3-sphere (points plus the vertex at infinity).
///
/// A finite cell `[a, b, c, d]` has `orient3d(a, b, c, d) > 0`; an infinite cell is positive once
/// `INF` is replaced by any point strictly outside its hull face.
struct Triangulation {
    pts: Vec<[f64; 3]>,
    cells: Vec<Cell>,
    alive: Vec<bool>,
    /// `2 * stamp`: in the current conflict region; `2 * stamp + 1`: tested, not in conflict.
    mark: Vec<u32>,
    free: Vec<u32>,
    stamp: u32,
    /// The point being inserted.
    cur: u32,
    /// Per vertex: coordinates relative to `cur`, valid when stamped with this insertion's `stamp`.
    rel: Vec<Rel>,
    rng: u32,
    /// A live cell near the last inserted point: where the next walk starts.
    last: u32,
    stack: Vec<u32>,
    conflict: Vec<u32>,
    boundary: Vec<BoundaryFace>,
    scratch: Scratch,
    /// At most [`LOCAL_VERTICES`]: cavities with more boundary vertices use the hash table.
    local_limit: u64,
}

/// Largest number of cavity-boundary vertices handled by [`Triangulation::link_local`].
const LOCAL_VERTICES: usize = 32;

/// `TRIANGLE[i]`: for a positive cell whose new vertex is at position `i`, the positions `(a, b, c)`
/// of the other three in the order making `(new, a, b, c)` an even permutation of the cell, so that
/// `a -> b -> c` orients the cavity boundary consistently across cells.
const TRIANGLE: [[usize; 3]; 4] = [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]];

/// Buffers for linking the new cells of one insertion.
#[derive(Default)]
struct Scratch {
    /// The new cells, in boundary-face order.
    created: Vec<u32>,
    /// Per vertex (and one slot for `INF`): `stamp << 32 | local number`.
    local: Vec<u64>,
    /// Per directed local edge: `stamp << 34 | cell << 2 | face`.
    matrix: Vec<u64>,
    /// Local numbers of each new cell's `(a, b, c)`.
    ends: Vec<[u8; 3]>,
    links: Vec<LinkSlot>,
}

impl Triangulation {
    /// The five cells of the tetrahedron `abcd` (not coplanar) and its four infinite neighbours.
    fn new(pts: Vec<[f64; 3]>, [a, b, c, d]: [u32; 4], capacity: usize) -> Option<Self> {
        let p = |v: u32| &pts[v as usize];
        let o = orient_sign(p(a), p(b), p(c), p(d));
        let first = if o > 0.0 {
            [a, b, c, d]
        } else if o < 0.0 {
            [b, a, c, d]
        } else {
            return None;
        };
        let mut verts = vec![first];
        for i in 0..4 {
            let mut v = first;
            v[i] = INF;
            // Flip the orientation: the outside of face i becomes the positive side.
            let (x, y) = if i < 2 { (2, 3) } else { (0, 1) };
            v.swap(x, y);
            verts.push(v);
        }
        let mut cells = Vec::with_capacity(capacity);
        for c in 0..5 {
            let mut n = [NO_CELL; 4];
            for (i, slot) in n.iter_mut().enumerate() {
                let face = sorted_face(verts[c], i);
                let found = (0..5)
                    .filter(|&e| e != c)
                    .find(|&e| (0..4).any(|j| sorted_face(verts[e], j) == face));
                *slot = found? as u32;
            }
            cells.push(Cell { v: verts[c], n });
        }
        let mut alive = Vec::with_capacity(capacity);
        alive.resize(5, true);
        let mut mark = Vec::with_capacity(capacity);
        mark.resize(5, 0);
        let rel = vec![Rel::default(); pts.len()];
        let n_pts = pts.len();
        Some(Self {
            pts,
            cells,
            alive,
            mark,
            free: Vec::new(),
            stamp: 0,
            cur: 0,
            rel,
            rng: 0x2545_F491,
            last: 0,
            stack: Vec::new(),
            conflict: Vec::new(),
            boundary: Vec::new(),
            scratch: Scratch {
                local: vec![0; n_pts + 1],
                matrix: vec![0; LOCAL_VERTICES * LOCAL_VERTICES],
                ..Scratch::default()
            },
            local_limit: LOCAL_VERTICES as u64,
        })
    }

    #[inline]
    fn pt(&self, v: u32) -> &[f64; 3] {
        &self.pts[v as usize]
    }

    #[inline]
    fn orient(&self, v: [u32; 4]) -> f64 {
        orient_sign(self.pt(v[0]), self.pt(v[1]), self.pt(v[2]), self.pt(v[3]))
    }

    /// Orientation of the (finite) tetrahedron `v` with vertex `i` replaced by `p`: positive iff `p`
    /// is strictly on the same side of face `i` as `v[i]` (for `v[i] == INF`: outside the hull face).
    #[inline]
    fn orient_sub(&self, v: [u32; 4], i: usize, p: u32) -> f64 {
        self.orient(replaced(v, i, p))
    }

    fn next_rand(&mut self) -> u32 {
        let mut x = self.rng;
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        self.rng = x;
        x
    }

    /// The coordinates of `v` relative to the point being inserted, cached for this insertion.
    #[inline]
    fn rel(&mut self, v: u32) -> Rel {
        let r = self.rel[v as usize];
        if r.stamp == self.stamp {
            return r;
        }
        let (a, p) = (&self.pts[v as usize], &self.pts[self.cur as usize]);
        let d = [a[0] - p[0], a[1] - p[1], a[2] - p[2]];
        let r = Rel {
            d,
            lift: d[0] * d[0] + d[1] * d[1] + d[2] * d[2],
            m: d[0].abs().max(d[1].abs()).max(d[2].abs()),
            stamp: self.stamp,
        };
        self.rel[v as usize] = r;
        r
    }

    /// `orient_sub(v, i, cur)` for the point being inserted, from the cached relative coordinates
    /// (same filter as [`orient_sign`], with `cur` as the fourth point; exact fallback).
    #[inline]
    fn orient_cur(&mut self, v: [u32; 4], i: usize) -> f64 {
        // Moving `cur` from position i to the end takes 3 - i transpositions.
        let (x, y, z, sign) = match i {
            0 => (v[1], v[2], v[3], -1.0),
            1 => (v[0], v[2], v[3], 1.0),
            2 => (v[0], v[1], v[3], -1.0),
            _ => (v[0], v[1], v[2], 1.0),
        };
        let (a, b, c) = (self.rel(x), self.rel(y), self.rel(z));
        let [ax, ay, az] = a.d;
        let [bx, by, bz] = b.d;
        let [cx, cy, cz] = c.d;
        let det = ax * (by * cz - bz * cy) + bx * (cy * az - cz * ay) + cx * (ay * bz - az * by);
        let m = a.m.max(b.m).max(c.m);
        let bound = ORIENT_BOUND * (m * m * m);
        let det = if det > bound || -det > bound {
            det
        } else {
            orient_exact(self.pt(x), self.pt(y), self.pt(z), self.pt(self.cur), det)
        };
        sign * det
    }

    /// Is the point being inserted strictly inside the (perturbed) circumsphere of finite cell `c`?
    #[inline]
    fn finite_conflict_cur(&mut self, v: [u32; 4]) -> bool {
        if v.contains(&INF) {
            return false;
        }
        let (a, b, cc, d) = (self.rel(v[0]), self.rel(v[1]), self.rel(v[2]), self.rel(v[3]));
        let [abc, bcd, cda, dab] = lifted_minors(a.d, b.d, cc.d, d.d);
        let det = (d.lift * abc - cc.lift * dab) + (b.lift * cda - a.lift * bcd);
        let m = a.m.max(b.m).max(cc.m).max(d.m);
        let m2 = m * m;
        let bound = INSPHERE_BOUND * (m2 * m2 * m);
        if det > bound {
            return true;
        }
        if -det > bound {
            return false;
        }
        let p = self.cur;
        let s = insphere_exact(
            self.pt(v[0]),
            self.pt(v[1]),
            self.pt(v[2]),
            self.pt(v[3]),
            self.pt(p),
            det,
        );
        if s != 0.0 {
            s > 0.0
        } else {
            self.perturbed_conflict(v, p)
        }
    }

    /// Is `p` strictly inside the (perturbed) circumsphere of the finite cell `c`? (Uncached; the
    /// insertion uses [`Self::finite_conflict_cur`]; this one checks it in tests.)
    #[cfg(test)]
    fn finite_conflict(&self, c: u32, p: u32) -> bool {
        let v = self.cells[c as usize].v;
        if v.contains(&INF) {
            return false;
        }
        let s = insphere_sign(
            self.pt(v[0]),
            self.pt(v[1]),
            self.pt(v[2]),
            self.pt(v[3]),
            self.pt(p),
        );
        if s != 0.0 {
            s > 0.0
        } else {
            self.perturbed_conflict(v, p)
        }
    }

    /// Tie-break of an exactly cospherical `insphere`: the lift of point k grows by ε^(N-k). The
    /// determinant is linear in each lift; the coefficient of `v[i]`'s lift has the sign of the
    /// orientation with `v[i]` replaced by `p`, that of `p`'s own lift is negative. The
    /// largest-ranked non-zero term decides.
    #[cold]
    fn perturbed_conflict(&self, v: [u32; 4], p: u32) -> bool {
        let mut ids = [v[0], v[1], v[2], v[3], p];
        ids.sort_unstable_by(|x, y| y.cmp(x));
        for id in ids {
            if id == p {
                return false;
            }
            let Some(i) = v.iter().position(|&x| x == id) else {
                return false;
            };
            let o = self.orient_sub(v, i, p);
            if o != 0.0 {
                return o > 0.0;
            }
        }
        // Only reachable for a duplicate point, which never gets here.
        false
    }

    /// Is the point being inserted in conflict with cell `c` (finite: inside its circumsphere;
    /// infinite: strictly outside its hull face, or on its plane and in conflict with the finite
    /// cell behind it)?
    #[inline]
    fn in_conflict(&mut self, cell: Cell) -> bool {
        match cell.v.iter().position(|&x| x == INF) {
            None => self.finite_conflict_cur(cell.v),
            Some(k) => {
                let o = self.orient_cur(cell.v, k);
                if o != 0.0 {
                    o > 0.0
                } else {
                    let behind = self.cells[cell.n[k] as usize].v;
                    self.finite_conflict_cur(behind)
                }
            }
        }
    }

    /// A cell in conflict with the point being inserted, found by a visibility walk from
    /// `self.last`.
    fn locate(&mut self) -> u32 {
        let mut c = self.last;
        let mut prev = NO_CELL;
        // The walk cannot cycle in a (perturbed) Delaunay triangulation; the cap is a safety net.
        let limit = 4 * self.cells.len() + 64;
        'walk: for _ in 0..limit {
            let cell = self.cells[c as usize];
            if let Some(k) = cell.v.iter().position(|&x| x == INF) {
                if self.orient_cur(cell.v, k) > 0.0 {
                    return c;
                }
                prev = c;
                c = cell.n[k];
                continue;
            }
            let r = self.next_rand() as usize;
            for t in 0..4 {
                let i = (r + t) & 3;
                let next = cell.n[i];
                if next != prev && self.orient_cur(cell.v, i) < 0.0 {
                    prev = c;
                    c = next;
                    continue 'walk;
                }
            }
            // p is in the closed tetrahedron and not a vertex: strictly inside its circumsphere.
            return c;
        }
        for c in 0..self.cells.len() as u32 {
            if self.alive[c as usize] && self.in_conflict(self.cells[c as usize]) {
                return c;
            }
        }
        NO_CELL
    }

    /// A slot for `cell`: a freed one, or a new one (`None` once cell ids would overflow).
    fn alloc(&mut self, cell: Cell) -> Option<u32> {
        if let Some(c) = self.free.pop() {
            self.cells[c as usize] = cell;
            self.alive[c as usize] = true;
            Some(c)
        } else if self.cells.len() < NO_CELL as usize {
            self.cells.push(cell);
            self.alive.push(true);
            self.mark.push(0);
            Some((self.cells.len() - 1) as u32)
        } else {
            None
        }
    }

    /// Bowyer–Watson insertion of vertex `p`; `false` if a consistency check failed.
    fn insert(&mut self, p: u32) -> bool {
        self.stamp += 1;
        self.cur = p;
        let start = self.locate();
        if start == NO_CELL {
            return false;
        }
        let inside = 2 * self.stamp;
        let outside = inside + 1;
        let mut stack = std::mem::take(&mut self.stack);
        let mut conflict = std::mem::take(&mut self.conflict);
        let mut boundary = std::mem::take(&mut self.boundary);
        let mut scratch = std::mem::take(&mut self.scratch);
        stack.clear();
        conflict.clear();
        boundary.clear();

        self.mark[start as usize] = inside;
        stack.push(start);
        conflict.push(start);
        let mut ok = true;
        while let Some(c) = stack.pop() {
            let around = self.cells[c as usize].n;
            for (i, &nb) in around.iter().enumerate() {
                let mk = self.mark[nb as usize];
                if mk == inside {
                    continue;
                }
                let cell = self.cells[nb as usize];
                if mk != outside {
                    if self.in_conflict(cell) {
                        self.mark[nb as usize] = inside;
                        stack.push(nb);
                        conflict.push(nb);
                        continue;
                    }
                    self.mark[nb as usize] = outside;
                }
                match cell.n.iter().position(|&x| x == c) {
                    Some(k) => boundary.push(BoundaryFace {
                        cell: c,
                        outside: nb,
                        i: i as u8,
                        k: k as u8,
                    }),
                    None => ok = false,
                }
            }
        }

        if ok {
            ok = self.fill_cavity(p, &boundary, &mut scratch);
            // Only now are the conflict cells free: the new ones were built from their vertices.
            for &c in &conflict {
                self.alive[c as usize] = false;
                self.free.push(c);
            }
        }
        self.stack = stack;
        self.conflict = conflict;
        self.boundary = boundary;
        self.scratch = scratch;
        ok
    }

    /// Builds the star of `p` over the cavity `boundary` and links it up; `false` if the boundary is
    /// not a closed surface.
    fn fill_cavity(&mut self, p: u32, boundary: &[BoundaryFace], scratch: &mut Scratch) -> bool {
        scratch.created.clear();
        for f in boundary {
            let i = f.i as usize;
            let v = replaced(self.cells[f.cell as usize].v, i, p);
            let n = replaced([NO_CELL; 4], i, f.outside);
            let Some(id) = self.alloc(Cell { v, n }) else {
                return false;
            };
            self.cells[f.outside as usize].n[f.k as usize] = id;
            scratch.created.push(id);
        }
        if let Some(&id) = scratch.created.last() {
            self.last = id;
        }
        match self.link_local(boundary, scratch) {
            Some(ok) => ok,
            None => self.link_hashed(boundary, scratch),
        }
    }

    /// Links the new cells to each other through a small matrix indexed by (local numbers of) the
    /// endpoints of directed cavity-boundary edges: the boundary is an oriented closed surface, so
    /// each directed edge occurs once and its partner is the reverse edge. `None` if the cavity has
    /// more than `local_limit` boundary vertices.
    fn link_local(&mut self, boundary: &[BoundaryFace], scratch: &mut Scratch) -> Option<bool> {
        let stamp = u64::from(self.stamp);
        let inf_slot = self.pts.len();
        let mut next = 0u64;
        let mut ok = true;
        let mut local = |v: u32, next: &mut u64| -> usize {
            let slot = &mut scratch.local[if v == INF { inf_slot } else { v as usize }];
            let fresh = *slot >> 32 != stamp;
            let id = if fresh { *next } else { *slot & 0xFFFF_FFFF };
            *slot = (stamp << 32) | id;
            *next += u64::from(fresh);
            id as usize
        };
        let mut ends = std::mem::take(&mut scratch.ends);
        ends.clear();
        for (f, &id) in boundary.iter().zip(&scratch.created) {
            let v = self.cells[id as usize].v;
            let [pa, pb, pc] = TRIANGLE[f.i as usize];
            let la = local(v[pa], &mut next);
            let lb = local(v[pb], &mut next);
            let lc = local(v[pc], &mut next);
            if next > self.local_limit {
                scratch.ends = ends;
                return None;
            }
            ends.push([la as u8, lb as u8, lc as u8]);
            // Directed edge a->b lies on the face opposite c, and so on.
            for (x, y, face) in [(la, lb, pc), (lb, lc, pa), (lc, la, pb)] {
                let slot = &mut scratch.matrix[x * LOCAL_VERTICES + y];
                ok &= *slot >> 34 != stamp;
                *slot = (stamp << 34) | (u64::from(id) << 2) | face as u64;
            }
        }
        for ((f, &id), e) in boundary.iter().zip(&scratch.created).zip(&ends) {
            let [pa, pb, pc] = TRIANGLE[f.i as usize];
            let [la, lb, lc] = e.map(usize::from);
            for (x, y, face) in [(la, lb, pc), (lb, lc, pa), (lc, la, pb)] {
                let partner = scratch.matrix[y * LOCAL_VERTICES + x];
                ok &= partner >> 34 == stamp;
                self.cells[id as usize].n[face] = ((partner >> 2) & 0xFFFF_FFFF) as u32;
            }
        }
        scratch.ends = ends;
        Some(ok)
    }

    /// As [`Self::link_local`] for large cavities: faces between new cells are matched through a
    /// hash table keyed by the boundary edge they contain (each such key occurs exactly twice).
    fn link_hashed(&mut self, boundary: &[BoundaryFace], scratch: &mut Scratch) -> bool {
        let links = &mut scratch.links;
        let needed = (6 * boundary.len()).next_power_of_two().max(64);
        if links.len() < needed {
            links.clear();
            links.resize(needed, LinkSlot::default());
        }
        let mask = links.len() - 1;
        let shift = 64 - links.len().trailing_zeros();
        let mut open = 0usize;
        let mut bad = false;
        for (f, &id) in boundary.iter().zip(&scratch.created) {
            let i = f.i as usize;
            let v = self.cells[id as usize].v;
            for j in 0..4u8 {
                if j == f.i {
                    continue;
                }
                // Face j of the new cell holds p and the boundary edge without v[j]: the two
                // positions other than i and j.
                let (x, y) = OTHER_TWO[i][j as usize];
                let key = edge_key(v[x], v[y]);
                let mut h = (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> shift) as usize;
                loop {
                    let slot = &mut links[h];
                    if slot.tag >> 3 != self.stamp {
                        *slot = LinkSlot {
                            key,
                            cell: id,
                            tag: (self.stamp << 3) | u32::from(j),
                        };
                        open += 1;
                        break;
                    }
                    if slot.key == key {
                        if slot.tag & 4 != 0 {
                            bad = true;
                        } else {
                            slot.tag |= 4;
                            open -= 1;
                            let (other, face) = (slot.cell, slot.tag & 3);
                            self.cells[id as usize].n[j as usize] = other;
                            self.cells[other as usize].n[face as usize] = id;
                        }
                        break;
                    }
                    h = (h + 1) & mask;
                }
            }
        }
        !bad && open == 0
    }

    /// Appends the edges (in input numbering) between vertices `< real`, with few repeats: the cells
    /// around an edge form a cycle, and only the cells whose id is below both cycle neighbours' emit
    /// it (at least one does: the smallest).
    fn edge_pairs(&self, real: u32, orig: &[u32], out: &mut Vec<(u32, u32)>) {
        out.reserve(self.cells.len() * 2);
        for (c, (cell, &alive)) in self.cells.iter().zip(&self.alive).enumerate() {
            if !alive {
                continue;
            }
            let c = c as u32;
            let (v, n) = (cell.v, cell.n);
            let mut index = 0;
            for x in 0..4 {
                index |= (usize::from(v[x] < real) << x) | (usize::from(c < n[x]) << (x + 4));
            }
            let mut emit = EDGE_EMIT[index];
            while emit != 0 {
                let (x, y) = EDGE_PAIRS[emit.trailing_zeros() as usize];
                out.push((orig[v[x] as usize], orig[v[y] as usize]));
                emit &= emit - 1;
            }
        }
    }
}

/// The six edges of a cell, as position pairs.
const EDGE_PAIRS: [(usize, usize); 6] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];

/// `EDGE_EMIT[real | below << 4]`, where bit x of `real` says vertex x is a real point and bit x of
/// `below` that the cell's id is below that of its neighbour x: bit e is set iff edge
/// `EDGE_PAIRS[e]` joins two real points and the cell is below both neighbours around it.
const EDGE_EMIT: [u8; 256] = {
    let mut table = [0u8; 256];
    let mut index = 0;
    while index < 256 {
        let mut e = 0;
        while e < 6 {
            let (x, y) = EDGE_PAIRS[e];
            let (z, w) = OTHER_TWO[x][y];
            let real = (index >> x) & (index >> y) & 1;
            let below = (index >> (z + 4)) & (index >> (w + 4)) & 1;
            table[index] |= ((real & below) << e) as u8;
            e += 1;
        }
        index += 1;
    }
    table
};

/// `v` with entry `i` replaced by `x` (built in registers: a store to one lane followed by a
/// whole-array load would stall store forwarding).
#[inline]
fn replaced(v: [u32; 4], i: usize, x: u32) -> [u32; 4] {
    [
        if i == 0 { x } else { v[0] },
        if i == 1 { x } else { v[1] },
        if i == 2 { x } else { v[2] },
        if i == 3 { x } else { v[3] },
    ]
}

/// `OTHER_TWO[i][j]`: the two positions of `0..4` other than `i` and `j` (`i != j`).
const OTHER_TWO: [[(usize, usize); 4]; 4] = [
    [(0, 0), (2, 3), (1, 3), (1, 2)],
    [(2, 3), (0, 0), (0, 3), (0, 2)],
    [(1, 3), (0, 3), (0, 0), (0, 1)],
    [(1, 2), (0, 2), (0, 1), (0, 0)],
];

/// The vertices of face `i` of a cell, sorted.
fn sorted_face(v: [u32; 4], i: usize) -> [u32; 3] {
    let mut f = [0u32; 3];
    let mut n = 0;
    for (j, &w) in v.iter().enumerate() {
        if j != i {
            f[n] = w;
            n += 1;
        }
    }
    f.sort_unstable();
    f
}

/// Euclidean minimum spanning tree by Prim on the complete graph (fallback only).
fn prim_mst(coords: &[[f64; 3]]) -> Vec<(u32, u32)> {
    let m = coords.len();
    let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|i| (a[i] - b[i]) * (a[i] - b[i])).sum::<f64>();
    let mut best = vec![f64::INFINITY; m];
    let mut from = vec![0u32; m];
    let mut done = vec![false; m];
    let mut edges = Vec::with_capacity(m.saturating_sub(1));
    let mut cur = 0usize;
    for _ in 1..m {
        done[cur] = true;
        let mut next = usize::MAX;
        for j in 0..m {
            if done[j] {
                continue;
            }
            let d = d2(&coords[cur], &coords[j]);
            if d < best[j] {
                best[j] = d;
                from[j] = cur as u32;
            }
            if next == usize::MAX || best[j] < best[next] {
                next = j;
            }
        }
        if next == usize::MAX {
            break;
        }
        edges.push((from[next], next as u32));
        cur = next;
    }
    edges
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::BTreeSet;

    fn f64p(p: &Point3) -> Coord3D<f64> {
        Coord3D {
            x: f64::from(p[0]),
            y: f64::from(p[1]),
            z: f64::from(p[2]),
        }
    }

    /// Reference: edges of all tetrahedra whose circumsphere has every other point strictly outside.
    fn brute_force_edges(pts: &[Point3]) -> BTreeSet<(u32, u32)> {
        let n = pts.len();
        let mut out = BTreeSet::new();
        for a in 0..n {
            for b in a + 1..n {
                for c in b + 1..n {
                    for d in c + 1..n {
                        let o = orient3d(f64p(&pts[a]), f64p(&pts[b]), f64p(&pts[c]), f64p(&pts[d]));
                        if o == 0.0 {
                            continue;
                        }
                        let (a2, b2) = if o > 0.0 { (a, b) } else { (b, a) };
                        let empty = (0..n).filter(|&e| e != a && e != b && e != c && e != d).all(|e| {
                            insphere(
                                f64p(&pts[a2]),
                                f64p(&pts[b2]),
                                f64p(&pts[c]),
                                f64p(&pts[d]),
                                f64p(&pts[e]),
                            ) < 0.0
                        });
                        if empty {
                            for (x, y) in [(a, b), (a, c), (a, d), (b, c), (b, d), (c, d)] {
                                out.insert((x as u32, y as u32));
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// No duplicates, no 4 coplanar, no 5 cospherical points.
    fn general_position(pts: &[Point3]) -> bool {
        let n = pts.len();
        for a in 0..n {
            for b in a + 1..n {
                for c in b + 1..n {
                    for d in c + 1..n {
                        let o = orient3d(f64p(&pts[a]), f64p(&pts[b]), f64p(&pts[c]), f64p(&pts[d]));
                        if o == 0.0 {
                            return false;
                        }
                        for e in d + 1..n {
                            let s = insphere(
                                f64p(&pts[a]),
                                f64p(&pts[b]),
                                f64p(&pts[c]),
                                f64p(&pts[d]),
                                f64p(&pts[e]),
                            );
                            if s == 0.0 {
                                return false;
                            }
                        }
                    }
                }
            }
        }
        true
    }

    fn dist2(a: &Point3, b: &Point3) -> f64 {
        (0..3).map(|i| (f64::from(a[i]) - f64::from(b[i])).powi(2)).sum()
    }

    /// Prim's MST of the complete graph over the given input indices.
    fn mst(pts: &[Point3], ids: &[u32]) -> Vec<(u32, u32)> {
        let m = ids.len();
        if m < 2 {
            return Vec::new();
        }
        let mut best = vec![f64::INFINITY; m];
        let mut from = vec![0usize; m];
        let mut done = vec![false; m];
        let mut cur = 0;
        let mut out = Vec::new();
        for _ in 1..m {
            done[cur] = true;
            let mut next = None;
            for j in 0..m {
                if done[j] {
                    continue;
                }
                let d = dist2(&pts[ids[cur] as usize], &pts[ids[j] as usize]);
                if d < best[j] {
                    best[j] = d;
                    from[j] = cur;
                }
                if next.is_none_or(|k: usize| best[j] < best[k]) {
                    next = Some(j);
                }
            }
            let next = next.expect("unfinished vertex");
            let (a, b) = (ids[from[next]], ids[next]);
            out.push((a.min(b), a.max(b)));
            cur = next;
        }
        out
    }

    /// Input indices of the first copies of the distinct finite points.
    fn first_copies(pts: &[Point3]) -> Vec<u32> {
        Prepared::new(pts).orig
    }

    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }

    /// Checks the output contract and everything the graph relies on; returns the edge set.
    fn check_contract(pts: &[Point3]) -> BTreeSet<(u32, u32)> {
        check_contract_with(pts, true)
    }

    /// As [`check_contract`]; `with_mst: false` skips the MST check, whose `f64` distances cannot
    /// rank edges of extreme magnitude exactly.
    fn check_contract_with(pts: &[Point3], with_mst: bool) -> BTreeSet<(u32, u32)> {
        let edges = delaunay_edges(pts);
        // Sorted, unique, i < j, in range.
        assert!(edges.windows(2).all(|w| w[0] < w[1]), "not sorted/unique");
        assert!(edges.iter().all(|&(i, j)| i < j && (j as usize) < pts.len()));
        let set: BTreeSet<_> = edges.iter().copied().collect();
        let finite: Vec<u32> = (0..pts.len() as u32)
            .filter(|&i| pts[i as usize].iter().all(|c| c.is_finite()))
            .collect();
        // Non-finite points have no edge.
        for &(i, j) in &edges {
            assert!(finite.contains(&i) && finite.contains(&j));
        }
        // Connected over all finite points.
        let mut parent: Vec<usize> = (0..pts.len()).collect();
        for &(i, j) in &edges {
            let (a, b) = (find(&mut parent, i as usize), find(&mut parent, j as usize));
            parent[a] = b;
        }
        if let Some(&r) = finite.first() {
            let root = find(&mut parent, r as usize);
            for &i in &finite {
                assert_eq!(find(&mut parent, i as usize), root, "point {i} not connected");
            }
        }
        // Every duplicate has exactly one edge, to its first copy.
        let firsts = first_copies(pts);
        let first_set: BTreeSet<u32> = firsts.iter().copied().collect();
        for &i in &finite {
            if first_set.contains(&i) {
                continue;
            }
            let first = firsts
                .iter()
                .copied()
                .find(|&f| dist2(&pts[f as usize], &pts[i as usize]) == 0.0)
                .expect("duplicate without first copy");
            let incident: Vec<_> = edges.iter().filter(|&&(a, b)| a == i || b == i).collect();
            assert_eq!(incident, vec![&(first, i)], "duplicate {i}");
        }
        // EMST over the distinct points is a subset.
        for e in mst(pts, &firsts).into_iter().filter(|_| with_mst) {
            assert!(set.contains(&e), "MST edge {e:?} missing");
        }
        check_triangulation(pts);
        set
    }

    /// Structural validity of the internal triangulation: orientation, adjacency, convex hull,
    /// local (hence global) Delaunay property including the perturbed tie-breaks, Euler characteristic.
    fn check_triangulation(pts: &[Point3]) {
        check_triangulation_with(pts, LOCAL_VERTICES);
        // The hash-table linking of large cavities, forced for every cavity.
        check_triangulation_with(pts, 0);
    }

    fn check_triangulation_with(pts: &[Point3], local_limit: usize) {
        let prep = Prepared::new(pts);
        let tri = match build_with(&prep.coords, local_limit, None) {
            Built::Tetrahedra(tri) => tri,
            Built::Failed => panic!("internal consistency check failed"),
            Built::Nothing | Built::Chain(_) => return,
        };
        let nv = tri.pts.len();
        let mut seen = vec![false; nv];
        let mut edges = BTreeSet::new();
        let mut cells = 0usize;
        for c in 0..tri.cells.len() {
            if !tri.alive[c] {
                continue;
            }
            cells += 1;
            let v = tri.cells[c].v;
            let infs = v.iter().filter(|&&x| x == INF).count();
            assert!(infs <= 1);
            for &x in &v {
                if x != INF {
                    seen[x as usize] = true;
                }
            }
            for a in 0..4 {
                for b in a + 1..4 {
                    edges.insert((v[a].min(v[b]), v[a].max(v[b])));
                }
            }
            if infs == 0 {
                assert!(tri.orient(v) > 0.0, "cell {c} not positive");
            } else {
                let k = v.iter().position(|&x| x == INF).expect("inf");
                for q in 0..nv as u32 {
                    if !v.contains(&q) {
                        assert!(
                            tri.orient_sub(v, k, q) <= 0.0,
                            "point {q} outside hull face of {c}"
                        );
                    }
                }
            }
            for i in 0..4 {
                let nb = tri.cells[c].n[i];
                assert!(tri.alive[nb as usize], "dead neighbour");
                let other = tri.cells[nb as usize];
                let k = other.n.iter().position(|&x| x as usize == c).expect("asymmetric");
                assert_eq!(sorted_face(v, i), sorted_face(other.v, k));
                let w = other.v[k];
                if infs == 0 && w != INF {
                    assert!(!tri.finite_conflict(c as u32, w), "cell {c} not locally Delaunay");
                }
            }
        }
        assert!(seen.iter().all(|&s| s), "vertex missing from triangulation");
        // Triangulated 3-sphere: V - E + F - T = 0 with F = 2T.
        assert_eq!(nv + 1 + cells, edges.len(), "Euler characteristic");
    }

    fn lcg_points(n: usize, seed: u64, scale: f32) -> Vec<Point3> {
        let mut rng = SplitMix64::new(seed);
        let mut u = move || rng.unit();
        (0..n).map(|_| [u() * scale, u() * scale, u() * scale]).collect()
    }

    fn point() -> impl Strategy<Value = Point3> {
        prop::array::uniform3(-100.0f32..100.0)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        #[test]
        fn general_position_matches_brute_force(pts in prop::collection::vec(point(), 4..=12)) {
            prop_assume!(general_position(&pts));
            let got = check_contract(&pts);
            prop_assert_eq!(got, brute_force_edges(&pts));
        }

        #[test]
        fn random_sets_contain_emst(pts in prop::collection::vec(point(), 0..300)) {
            check_contract(&pts);
        }

        /// Any finite coordinates, from subnormal to huge: no panic, a valid triangulation, connected.
        /// (The MST check is skipped: `f64` distances cannot rank such edges exactly.)
        #[test]
        fn arbitrary_finite_coordinates(pts in prop::collection::vec(
            prop::array::uniform3(
                prop::num::f32::NORMAL | prop::num::f32::SUBNORMAL | prop::num::f32::ZERO
                    | prop::num::f32::NEGATIVE | prop::num::f32::POSITIVE
            ),
            0..40,
        )) {
            check_contract_with(&pts, false);
        }

        #[test]
        fn lattice_sets_degenerate(pts in prop::collection::vec(prop::array::uniform3(0i8..4), 0..80)) {
            let pts: Vec<Point3> = pts.iter().map(|p| p.map(f32::from)).collect();
            check_contract(&pts);
        }

        #[test]
        fn planar_sets(xy in prop::collection::vec(prop::array::uniform2(-1000i16..1000), 0..150)) {
            // Exactly on the tilted plane z = x + 2y + 3 (all values exact in f32).
            let pts: Vec<Point3> = xy
                .iter()
                .map(|&[x, y]| [f32::from(x), f32::from(y), f32::from(x) + 2.0 * f32::from(y) + 3.0])
                .collect();
            check_contract(&pts);
        }

        #[test]
        fn planar_general_position_matches_2d_brute_force(
            xy in prop::collection::vec(prop::array::uniform2(-100.0f32..100.0), 3..=12)
        ) {
            let c = |p: &[f32; 2]| Coord { x: f64::from(p[0]), y: f64::from(p[1]) };
            let n = xy.len();
            let mut reference = BTreeSet::new();
            for a in 0..n {
                for b in a + 1..n {
                    for d in b + 1..n {
                        let o = orient2d(c(&xy[a]), c(&xy[b]), c(&xy[d]));
                        prop_assume!(o != 0.0);
                        let (a2, b2) = if o > 0.0 { (a, b) } else { (b, a) };
                        let mut empty = true;
                        for e in (0..n).filter(|&e| e != a && e != b && e != d) {
                            let s = robust::incircle(c(&xy[a2]), c(&xy[b2]), c(&xy[d]), c(&xy[e]));
                            prop_assume!(s != 0.0);
                            empty &= s < 0.0;
                        }
                        if empty {
                            for (x, y) in [(a, b), (a, d), (b, d)] {
                                reference.insert((x as u32, y as u32));
                            }
                        }
                    }
                }
            }
            let pts: Vec<Point3> = xy.iter().map(|p| [p[0], p[1], 7.5]).collect();
            prop_assert_eq!(check_contract(&pts), reference);
        }

        #[test]
        fn collinear_sets_give_chain(ts in prop::collection::vec(-1000i32..1000, 0..60)) {
            let pts: Vec<Point3> =
                ts.iter().map(|&t| [1.0 + 2.0 * t as f32, 3.0 - t as f32, 5.0 * t as f32]).collect();
            let got = check_contract(&pts);
            // Expected: consecutive distinct parameters joined (first copies), duplicates to first copy.
            let mut firsts: Vec<u32> = first_copies(&pts);
            firsts.sort_by_key(|&i| ts[i as usize]);
            let mut want: BTreeSet<(u32, u32)> =
                firsts.windows(2).map(|w| (w[0].min(w[1]), w[0].max(w[1]))).collect();
            for (i, &t) in ts.iter().enumerate() {
                let f = firsts.iter().copied().find(|&f| ts[f as usize] == t).expect("first");
                if f as usize != i {
                    want.insert((f, i as u32));
                }
            }
            prop_assert_eq!(got, want);
        }

        #[test]
        fn duplicates_join_first_copy(
            base in prop::collection::vec(point(), 1..40),
            picks in prop::collection::vec(any::<prop::sample::Index>(), 0..40),
        ) {
            let mut pts = base.clone();
            pts.extend(picks.iter().map(|ix| base[ix.index(base.len())]));
            let all = check_contract(&pts);
            // Without the duplicates the edges are those of the distinct points.
            let firsts = first_copies(&pts);
            let distinct: Vec<Point3> = firsts.iter().map(|&i| pts[i as usize]).collect();
            let sub: BTreeSet<(u32, u32)> = delaunay_edges(&distinct)
                .into_iter()
                .map(|(a, b)| (firsts[a as usize], firsts[b as usize]))
                .collect();
            let kept: BTreeSet<(u32, u32)> =
                all.iter().copied().filter(|(a, b)| firsts.contains(a) && firsts.contains(b)).collect();
            prop_assert_eq!(kept, sub);
        }

        #[test]
        fn permutation_invariant_in_general_position(
            pts in prop::collection::vec(point(), 4..60),
            seed in any::<u64>(),
        ) {
            let mut perm: Vec<usize> = (0..pts.len()).collect();
            let mut rng = SplitMix64::new(seed);
            for i in (1..perm.len()).rev() {
                perm.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
            }
            let shuffled: Vec<Point3> = perm.iter().map(|&i| pts[i]).collect();
            let a: BTreeSet<(u32, u32)> = delaunay_edges(&pts).into_iter().collect();
            let b: BTreeSet<(u32, u32)> = delaunay_edges(&shuffled)
                .into_iter()
                .map(|(x, y)| {
                    let (x, y) = (perm[x as usize] as u32, perm[y as usize] as u32);
                    (x.min(y), x.max(y))
                })
                .collect();
            prop_assert_eq!(a, b);
        }
    }

    /// Edges when the distinct points are inserted in the order given by `seed` (a plain shuffle).
    fn edges_in_shuffled_order(pts: &[Point3], seed: u64) -> Vec<(u32, u32)> {
        let prep = Prepared::new(pts);
        let mut order: Vec<u32> = (0..prep.coords.len() as u32).collect();
        let mut rng = SplitMix64::new(seed);
        for i in (1..order.len()).rev() {
            order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
        }
        let built = build_with(&prep.coords, LOCAL_VERTICES, Some(order));
        assert!(!matches!(built, Built::Failed));
        assemble(&prep, built, pts.len())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(100))]

        /// The symbolic perturbation makes the triangulation unique, so even for massively degenerate
        /// sets the insertion order must not matter.
        #[test]
        fn insertion_order_does_not_matter(
            pts in prop::collection::vec(prop::array::uniform3(0i8..5), 0..70),
            seed in any::<u64>(),
        ) {
            let pts: Vec<Point3> = pts.iter().map(|p| p.map(f32::from)).collect();
            let reference = delaunay_edges(&pts);
            prop_assert_eq!(edges_in_shuffled_order(&pts, seed), reference.clone());
            prop_assert_eq!(edges_in_shuffled_order(&pts, seed ^ 0x5555), reference);
        }
    }

    fn sign(x: f64) -> i8 {
        if x > 0.0 {
            1
        } else if x < 0.0 {
            -1
        } else {
            0
        }
    }

    /// The floating-point filters (plain and cached) against the exact predicates, on random and on
    /// nearly coplanar / cospherical configurations where the filters must hand over.
    #[test]
    fn filtered_predicates_agree_with_exact() {
        let mut rng = SplitMix64::new(77);
        let mut u = move || rng.unit_f64() * 2.0 - 1.0;
        let mut near_zero = 0;
        for case in 0..20_000 {
            let mut pts: Vec<[f64; 3]> = (0..5).map(|_| [u(), u(), u()]).collect();
            match case % 6 {
                // On a sphere, rounded to f32: nearly cospherical.
                1 => {
                    for p in &mut pts {
                        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                        *p = p.map(|c| f64::from((c / r * 3.0) as f32));
                    }
                }
                // The fifth point on the plane of the first three, rounded: nearly coplanar.
                2 => {
                    let (s, t) = (u(), u());
                    pts[4] = [0, 1, 2].map(|k| {
                        let v = pts[0][k] + s * (pts[1][k] - pts[0][k]) + t * (pts[2][k] - pts[0][k]);
                        f64::from(v as f32)
                    });
                }
                // Exactly cospherical integer points (the cube corners and friends).
                3 => {
                    let corner = |i: u64| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64];
                    let pick = (u().abs() * 8.0) as u64;
                    pts = (0..5).map(|k| corner((pick + 3 * k) % 8)).collect();
                }
                // Exactly cospherical integers near the limit of the exact floating-point path:
                // signed permutations of (72, 108, 216), all at distance 252 from the origin.
                4 => {
                    let base = [72.0, 108.0, 216.0];
                    let perms = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
                    let mut chosen: Vec<[f64; 3]> = Vec::new();
                    while chosen.len() < 5 {
                        let k = (u().abs() * 48.0) as usize % 48;
                        let (perm, signs) = (perms[k % 6], k / 6);
                        let q = [0, 1, 2].map(|i| {
                            if (signs >> i) & 1 == 1 {
                                -base[perm[i]]
                            } else {
                                base[perm[i]]
                            }
                        });
                        if !chosen.contains(&q) {
                            chosen.push(q);
                        }
                    }
                    pts = chosen;
                }
                // Large integers, the fifth point exactly on the plane of the first three.
                5 => {
                    let mut int = || [0, 1, 2].map(|_| (u() * 10000.0).round());
                    let (a, b, c, d) = (int(), int(), int(), int());
                    pts = vec![a, b, c, d, [0, 1, 2].map(|k| b[k] + c[k] - a[k])];
                }
                _ => {}
            }
            let c = |i: usize| c3(&pts[i]);
            let o = orient3d(c(0), c(1), c(2), c(3));
            assert_eq!(sign(orient_sign(&pts[0], &pts[1], &pts[2], &pts[3])), sign(o));
            if o == 0.0 {
                continue;
            }
            let exact = insphere(c(0), c(1), c(2), c(3), c(4));
            if o > 0.0 {
                assert_eq!(
                    sign(insphere_sign(&pts[0], &pts[1], &pts[2], &pts[3], &pts[4])),
                    sign(exact)
                );
            }
            near_zero += usize::from(exact.abs() < 1e-12);
            let Some(mut tri) = Triangulation::new(pts.clone(), [0, 1, 2, 3], 16) else {
                panic!("non-degenerate tetrahedron rejected");
            };
            tri.stamp = 1;
            tri.cur = 4;
            let v = tri.cells[0].v;
            for i in 0..4 {
                let exact = tri.orient_sub(v, i, 4);
                assert_eq!(sign(tri.orient_cur(v, i)), sign(exact), "case {case} face {i}");
            }
            assert_eq!(
                tri.finite_conflict_cur(v),
                tri.finite_conflict(0, 4),
                "case {case}"
            );
            let sphere = insphere(
                c3(&pts[v[0] as usize]),
                c3(&pts[v[1] as usize]),
                c3(&pts[v[2] as usize]),
                c3(&pts[v[3] as usize]),
                c(4),
            );
            if sphere != 0.0 {
                assert_eq!(tri.finite_conflict_cur(v), sphere > 0.0);
            }
        }
        assert!(
            near_zero > 1000,
            "near-degenerate cases not exercised ({near_zero})"
        );
    }

    #[test]
    fn tiny_inputs() {
        assert!(delaunay_edges(&[]).is_empty());
        assert!(delaunay_edges(&[[1.0, 2.0, 3.0]]).is_empty());
        assert_eq!(delaunay_edges(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), vec![(0, 1)]);
        assert_eq!(delaunay_edges(&[[0.0, 0.0, 0.0], [-0.0, 0.0, 0.0]]), vec![(0, 1)]);
        assert_eq!(
            delaunay_edges(&[[1.0, 1.0, 1.0]; 5]),
            vec![(0, 1), (0, 2), (0, 3), (0, 4)]
        );
        assert_eq!(
            delaunay_edges(&[[0.0, 0.0, 0.0], [2.0, 2.0, 2.0], [1.0, 1.0, 1.0]]),
            vec![(0, 2), (1, 2)]
        );
        assert_eq!(
            delaunay_edges(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
            vec![(0, 1), (0, 2), (1, 2)]
        );
        assert_eq!(
            delaunay_edges(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
            vec![(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
        );
        // Cocircular square: four sides and exactly one diagonal.
        let square = delaunay_edges(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0]]);
        assert_eq!(square.len(), 5);
        for e in [(0, 1), (1, 2), (2, 3), (0, 3)] {
            assert!(square.contains(&e));
        }
    }

    #[test]
    fn non_finite_points_are_ignored() {
        let mut pts = lcg_points(50, 3, 10.0);
        pts[7] = [f32::NAN, 0.0, 0.0];
        pts[20] = [1.0, f32::INFINITY, 0.0];
        let edges = check_contract(&pts);
        assert!(edges.iter().all(|&(a, b)| a != 7 && b != 7 && a != 20 && b != 20));
        assert!(delaunay_edges(&[[f32::NAN; 3]; 4]).is_empty());
    }

    #[test]
    fn regular_grid_has_all_axis_edges() {
        for k in [2usize, 3, 6, 10] {
            let mut pts = Vec::new();
            for x in 0..k {
                for y in 0..k {
                    for z in 0..k {
                        pts.push([x as f32, y as f32, z as f32 * 0.5]);
                    }
                }
            }
            let edges = check_contract(&pts);
            let id = |x: usize, y: usize, z: usize| ((x * k + y) * k + z) as u32;
            for x in 0..k {
                for y in 0..k {
                    for z in 0..k {
                        for (dx, dy, dz) in [(1, 0, 0), (0, 1, 0), (0, 0, 1)] {
                            if x + dx < k && y + dy < k && z + dz < k {
                                assert!(edges.contains(&(id(x, y, z), id(x + dx, y + dy, z + dz))));
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn cospherical_and_structured_sets() {
        // All integer points on the sphere of radius 5 (plus its centre), massively cospherical.
        let mut sphere = Vec::new();
        for x in -5i32..=5 {
            for y in -5i32..=5 {
                for z in -5i32..=5 {
                    if x * x + y * y + z * z == 25 {
                        sphere.push([x as f32, y as f32, z as f32]);
                    }
                }
            }
        }
        check_contract(&sphere);
        sphere.push([0.0, 0.0, 0.0]);
        check_contract(&sphere);
        // Cube corners.
        let cube: Vec<Point3> = (0..8)
            .map(|i| [(i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32])
            .collect();
        check_contract(&cube);
        // Floor and wall grids meeting at a corner, as on real frames, with a few duplicates.
        let mut room = Vec::new();
        for a in 0..15 {
            for b in 0..15 {
                room.push([a as f32 * 0.1, 1.5, 2.0 + b as f32 * 0.1]);
                room.push([a as f32 * 0.1, 1.5 - b as f32 * 0.1, 3.4]);
            }
        }
        let head: Vec<Point3> = room[..10].to_vec();
        room.extend(head);
        check_contract(&room);
        // A noisy plane: nearly but not exactly coplanar.
        let noisy: Vec<Point3> = lcg_points(400, 11, 1.0)
            .iter()
            .map(|p| [p[0], p[1], 2.0 + p[2] * 1e-6])
            .collect();
        check_contract(&noisy);
    }

    #[test]
    fn large_random_sets_are_valid() {
        for (n, seed) in [(2000, 1), (1000, 2)] {
            check_contract(&lcg_points(n, seed, 5.0));
        }
        // Extreme magnitudes stay exact.
        let mut pts = lcg_points(100, 5, 1.0);
        pts.push([3.0e38, -3.0e38, 1.0e-40]);
        pts.push([-1.0e-38, 2.0e38, 3.0e38]);
        check_contract_with(&pts, false);
    }

    #[test]
    fn hilbert_curve_steps_between_neighbouring_cells() {
        let bits = 3;
        let side = 1u32 << bits;
        let mut cells: Vec<([u32; 3], u64)> = Vec::new();
        for x in 0..side {
            for y in 0..side {
                for z in 0..side {
                    cells.push(([x, y, z], hilbert_key([x, y, z], bits)));
                }
            }
        }
        cells.sort_by_key(|c| c.1);
        for (i, c) in cells.iter().enumerate() {
            assert_eq!(c.1, i as u64, "keys are a bijection");
        }
        for w in cells.windows(2) {
            let d: u32 = (0..3).map(|i| w[0].0[i].abs_diff(w[1].0[i])).sum();
            assert_eq!(d, 1);
        }
    }
}
