//! Geodesic (shortest collision-free path) distances on the floor plan for a disc robot of radius `r`
//! among axis-aligned rectangular obstacles inside a boundary rectangle.
//!
//! Method: free space is `bounds` shrunk by `r` minus the obstacles grown by `r` (rounded
//! rectangles), so a shortest path is a chain of straight segments tangent to the corner circles
//! (radius `r`, centred on rectangle corners) and arcs of those circles. [`GeodesicMap::new`] builds
//! this tangent visibility graph exactly: the free part of each corner's quarter arc (analytic
//! clipping), every bitangent of two corner circles that touches free arcs and keeps clearance `r`
//! from every rectangle (exact segment-to-rectangle distance, culled by a uniform grid), and arc edges
//! between neighbouring tangent points. [`GeodesicMap::distance_field`] runs Dijkstra from a goal;
//! [`DistanceField::distance_from`] then tries the tangents from the query point in order of their
//! exact path length (best-first over the boxes, lower bound = tangent length + the box's best goal
//! distance, boxes in the shadow of a known blocker skipped); the first visible one is optimal.
//!
//! Error bound: exact up to rounding (f64 inside, f32 out) and the tolerance [`EPS`] = 1 µm (free
//! means distance >= `r - EPS`, so a passage narrower than `2r` by under 2 µm counts as open).
//! Polylines from [`GeodesicMap::path`] sample arcs by chords (<= 0.03 rad, <= 10 µm sagitta): at
//! most a relative 4e-5 shorter than the distance, at most 10 µm inside the grown corners.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::{FRAC_PI_2, TAU};
use std::fmt;

use nalgebra::{Point2, Vector2};

use crate::scene::Rect;

/// Distance slack (metres): free means distance >= `r - EPS` to every rectangle.
pub const EPS: f64 = 1e-6;
/// How far (radians) a tangent direction may fall outside a free arc and still be clamped onto it;
/// the clamped segment is still tested for clearance.
const ANG_TOL: f64 = 1e-4;
/// Smallest robot radius used (metres); a zero radius would make the corner circles points.
const MIN_RADIUS: f64 = 1e-4;
/// Smallest rectangle side (metres); thinner rectangles are widened about their centre to this.
const MIN_SIDE: f64 = 1e-5;
/// Largest chord angle and sagitta when an arc is turned into a polyline.
const MAX_ARC_STEP: f64 = 0.03;
const ARC_SAGITTA: f64 = 1e-5;

/// A point on the floor `(x, z)`.
type P = Point2<f64>;
/// A displacement or direction on the floor.
type V = Vector2<f64>;

fn to64(p: [f32; 2]) -> P {
    P::new(f64::from(p[0]), f64::from(p[1]))
}

fn to32(p: P) -> [f32; 2] {
    [p.x as f32, p.y as f32]
}

/// Squared distance from `c` to the segment `a`-`b`.
fn segment_point_dist2(a: P, b: P, c: P) -> f64 {
    let d = b - a;
    let len2 = d.dot(&d);
    let t = if len2 > 0.0 {
        ((c - a).dot(&d) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = a + d * t;
    let e = c - q;
    e.dot(&e)
}

/// An axis-aligned box in double precision, `min <= max`.
type Aabb = Rect<f64>;

/// `r` in double precision with `min <= max` and sides of at least [`MIN_SIDE`]; `None` if not
/// finite.
fn normalised_box(r: &Rect) -> Option<Aabb> {
    let v = [r.min[0], r.min[1], r.max[0], r.max[1]];
    if v.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let mut min = [f64::from(v[0].min(v[2])), f64::from(v[1].min(v[3]))];
    let mut max = [f64::from(v[0].max(v[2])), f64::from(v[1].max(v[3]))];
    for k in 0..2 {
        if max[k] - min[k] < MIN_SIDE {
            let c = 0.5 * (min[k] + max[k]);
            min[k] = c - 0.5 * MIN_SIDE;
            max[k] = c + 0.5 * MIN_SIDE;
        }
    }
    Some(Aabb { min, max })
}

/// Whether the segment `a`-`b` comes closer than `thr` (> 0) to the box.
fn segment_near_box(a: P, b: P, bx: &Aabb, thr: f64) -> bool {
    let (x0, x1) = (a[0].min(b[0]), a[0].max(b[0]));
    let (z0, z1) = (a[1].min(b[1]), a[1].max(b[1]));
    if x1 <= bx.min[0] - thr || x0 >= bx.max[0] + thr || z1 <= bx.min[1] - thr || z0 >= bx.max[1] + thr {
        return false;
    }
    let corners = bx.corners().map(P::from);
    // Does the segment cross the closed box? Its bounding box overlaps the box and the box's corners
    // are not all strictly on one side of its line.
    if x1 >= bx.min[0] && x0 <= bx.max[0] && z1 >= bx.min[1] && z0 <= bx.max[1] {
        let d = b - a;
        let side = |c: P| d[0] * (c[1] - a[1]) - d[1] * (c[0] - a[0]);
        let s = corners.map(side);
        if !(s.iter().all(|&v| v > 0.0) || s.iter().all(|&v| v < 0.0)) {
            return true;
        }
    }
    // Disjoint convex sets: the distance is reached at a segment end or a box corner.
    let t2 = thr * thr;
    bx.distance_squared_to(a.into()) < t2
        || bx.distance_squared_to(b.into()) < t2
        || corners.iter().any(|&c| segment_point_dist2(a, b, c) < t2)
}

/// Whether the segment `a`-`b` meets the closed box (slab test).
fn segment_meets_box(a: P, b: P, bx: &Aabb) -> bool {
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for k in 0..2 {
        let d = b[k] - a[k];
        if d == 0.0 {
            if a[k] < bx.min[k] || a[k] > bx.max[k] {
                return false;
            }
        } else {
            let (u, v) = ((bx.min[k] - a[k]) / d, (bx.max[k] - a[k]) / d);
            t0 = t0.max(u.min(v));
            t1 = t1.min(u.max(v));
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}

/// A uniform grid over the bounds listing, per cell, the boxes whose grown box touches the cell.
#[derive(Debug, Clone)]
struct Grid {
    origin: P,
    cell: f64,
    inv: f64,
    nx: usize,
    nz: usize,
    start: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    fn new(area: &Aabb, boxes: &[Aabb], pad: f64) -> Self {
        let w = (area.max[0] - area.min[0]).max(1e-3);
        let d = (area.max[1] - area.min[1]).max(1e-3);
        let n = boxes.len().max(1) as f64;
        let cell = (w * d / (2.0 * n)).sqrt().max(0.25).max((w * d / 1e6).sqrt());
        let nx = ((w / cell).ceil() as usize).max(1);
        let nz = ((d / cell).ceil() as usize).max(1);
        let mut grid = Self {
            origin: P::from(area.min),
            cell,
            inv: 1.0 / cell,
            nx,
            nz,
            start: vec![0; nx * nz + 1],
            items: Vec::new(),
        };
        let spans: Vec<[usize; 4]> = boxes
            .iter()
            .map(|b| {
                let g = b.inflated(pad + EPS);
                [
                    grid.ix(g.min[0]),
                    grid.iz(g.min[1]),
                    grid.ix(g.max[0]),
                    grid.iz(g.max[1]),
                ]
            })
            .collect();
        for s in &spans {
            for j in s[1]..=s[3] {
                for i in s[0]..=s[2] {
                    grid.start[j * nx + i + 1] += 1;
                }
            }
        }
        for k in 0..nx * nz {
            grid.start[k + 1] += grid.start[k];
        }
        let mut fill = grid.start.clone();
        grid.items = vec![0; grid.start[nx * nz] as usize];
        for (k, s) in spans.iter().enumerate() {
            for j in s[1]..=s[3] {
                for i in s[0]..=s[2] {
                    let c = j * nx + i;
                    grid.items[fill[c] as usize] = k as u32;
                    fill[c] += 1;
                }
            }
        }
        grid
    }

    fn index(&self, v: f64, origin: f64, n: usize) -> usize {
        let f = ((v - origin) * self.inv).floor();
        if f >= (n - 1) as f64 {
            n - 1
        } else if f > 0.0 {
            f as usize
        } else {
            0
        }
    }

    fn ix(&self, x: f64) -> usize {
        self.index(x, self.origin[0], self.nx)
    }

    fn iz(&self, z: f64) -> usize {
        self.index(z, self.origin[1], self.nz)
    }

    fn items(&self, i: usize, j: usize) -> &[u32] {
        let c = j * self.nx + i;
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

/// A corner circle: centre, outward signs of its quarter (local frame `x' = sx (x - cx)`,
/// `z' = sz (z - cz)`, arc `r (cos phi, sin phi)`, `phi` in [0, pi/2]) and its free arcs.
#[derive(Debug, Clone, Copy)]
struct Circle {
    centre: P,
    sign: V,
    intervals: [u32; 2],
}

impl Circle {
    fn point(&self, phi: f64, r: f64) -> P {
        P::new(
            self.centre[0] + self.sign[0] * r * phi.cos(),
            self.centre[1] + self.sign[1] * r * phi.sin(),
        )
    }
}

/// A free arc `[lo, hi]` of a circle with its graph nodes (sorted by angle).
#[derive(Debug, Clone, Copy)]
struct Interval {
    circle: u32,
    lo: f64,
    hi: f64,
    nodes: [u32; 2],
}

/// A tangent point on a free arc.
#[derive(Debug, Clone, Copy)]
struct Node {
    interval: u32,
    phi: f64,
    pos: P,
}

/// `phi` in [0, pi/2] with `cos phi <= u` iff `phi >= acos_lo(u)`; also for `<`.
fn acos_lo(u: f64) -> f64 {
    if u >= 1.0 {
        f64::NEG_INFINITY
    } else if u <= -1.0 {
        f64::INFINITY
    } else {
        u.acos()
    }
}

/// `cos phi >= u` iff `phi <= acos_hi(u)`.
fn acos_hi(u: f64) -> f64 {
    if u <= -1.0 {
        f64::INFINITY
    } else if u > 1.0 {
        f64::NEG_INFINITY
    } else {
        u.acos()
    }
}

/// `sin phi >= u` iff `phi >= asin_lo(u)`.
fn asin_lo(u: f64) -> f64 {
    if u <= -1.0 {
        f64::NEG_INFINITY
    } else if u > 1.0 {
        f64::INFINITY
    } else {
        u.asin()
    }
}

/// `sin phi <= u` iff `phi <= asin_hi(u)`.
fn asin_hi(u: f64) -> f64 {
    if u >= 1.0 {
        f64::INFINITY
    } else if u < -1.0 {
        f64::NEG_INFINITY
    } else {
        u.asin()
    }
}

/// The angles of the unit quarter arc inside the box `[x0, x1] x [z0, z1]` (coordinates / r).
fn arc_in_box(x0: f64, x1: f64, z0: f64, z1: f64) -> (f64, f64) {
    (
        acos_lo(x1).max(asin_lo(z0)).max(0.0),
        acos_hi(x0).min(asin_hi(z1)).min(FRAC_PI_2),
    )
}

/// `[lo, hi]` minus the union of the open intervals `blocked`.
fn subtract(lo: f64, hi: f64, mut blocked: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    blocked.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out = Vec::new();
    let mut cur = lo;
    for (a, b) in blocked {
        if a >= hi {
            break;
        }
        if b <= cur {
            continue;
        }
        if a >= cur {
            out.push((cur, a));
        }
        cur = b;
    }
    if cur <= hi {
        out.push((cur, hi));
    }
    out
}

/// A total order on f64 keys for a min-heap.
#[derive(Debug, Clone, Copy)]
struct MinItem {
    key: f64,
    id: u32,
}

impl PartialEq for MinItem {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}

impl Eq for MinItem {}

impl PartialOrd for MinItem {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for MinItem {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .key
            .total_cmp(&self.key)
            .then_with(|| other.id.cmp(&self.id))
    }
}

/// The last few boxes that blocked a segment in one query (they tend to block the next one too).
#[derive(Debug, Default)]
struct Blockers {
    items: [u32; 8],
    len: usize,
    next: usize,
}

impl Blockers {
    fn push(&mut self, k: u32) {
        self.items[self.next] = k;
        self.next = (self.next + 1) % self.items.len();
        self.len = (self.len + 1).min(self.items.len());
    }
}

/// The tangent visibility graph of one scene for one robot radius.
#[derive(Clone)]
pub struct GeodesicMap {
    bounds: Rect,
    free_box: Aabb,
    radius: f64,
    boxes: Vec<Aabb>,
    grid: Grid,
    circles: Vec<Circle>,
    /// The circles of each box (a range).
    box_circles: Vec<[u32; 2]>,
    intervals: Vec<Interval>,
    nodes: Vec<Node>,
    adj_start: Vec<u32>,
    adj: Vec<(u32, f64)>,
}

impl fmt::Debug for GeodesicMap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GeodesicMap")
            .field("bounds", &self.bounds)
            .field("radius", &self.radius)
            .field("obstacles", &self.boxes.len())
            .field("circles", &self.circles.len())
            .field("nodes", &self.nodes.len())
            .field("edges", &(self.adj.len() / 2))
            .finish()
    }
}

impl GeodesicMap {
    /// Builds the graph for `obstacles` inside `bounds` and a robot of `radius` (at least 0.1 mm;
    /// obstacle sides under 10 µm are widened to 10 µm).
    pub fn new(bounds: Rect, obstacles: &[Rect], radius: f32) -> Self {
        let r = f64::from(radius).max(MIN_RADIUS);
        let outer = normalised_box(&bounds).unwrap_or(Aabb::new(0.0, 0.0, 0.0, 0.0));
        let free_box = outer.inflated(-r);
        let boxes: Vec<Aabb> = obstacles
            .iter()
            .filter_map(normalised_box)
            .filter(|b| b.inflated(r).overlaps(&outer))
            .collect();
        let grid = Grid::new(&outer, &boxes, r);
        let mut map = Self {
            bounds,
            free_box,
            radius: r,
            boxes,
            grid,
            circles: Vec::new(),
            box_circles: Vec::new(),
            intervals: Vec::new(),
            nodes: Vec::new(),
            adj_start: vec![0],
            adj: Vec::new(),
        };
        if !free_box.is_empty() {
            map.build_circles();
            map.build_edges();
        }
        map
    }

    /// The robot radius the map was built for (after clamping to at least 0.1 mm).
    pub fn radius(&self) -> f32 {
        self.radius as f32
    }

    /// The boundary rectangle.
    pub fn bounds(&self) -> Rect {
        self.bounds
    }

    /// Number of graph nodes (tangent points).
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Number of straight graph edges (bitangents); arc edges come on top.
    pub fn edge_count(&self) -> usize {
        self.adj.len() / 2
    }

    /// Whether a disc of the map's radius at `p` stays inside the bounds and off every obstacle.
    pub fn is_free(&self, p: [f32; 2]) -> bool {
        self.is_free64(to64(p))
    }

    /// Signed clearance of the disc at `p` (metres): the smallest of the distances to the obstacles
    /// minus the radius and to the shrunk bounds' edges; negative when `p` is not free. O(obstacles).
    pub fn clearance(&self, p: [f32; 2]) -> f32 {
        let p = to64(p);
        let fb = &self.free_box;
        let mut c = (p[0] - fb.min[0])
            .min(fb.max[0] - p[0])
            .min(p[1] - fb.min[1])
            .min(fb.max[1] - p[1]);
        for b in &self.boxes {
            c = c.min(b.distance_squared_to(p.into()).sqrt() - self.radius);
        }
        c as f32
    }

    /// Shortest collision-free path length, None when unreachable or either end not free.
    pub fn distance(&self, a: [f32; 2], b: [f32; 2]) -> Option<f32> {
        if !self.is_free(a) {
            return None;
        }
        self.distance_field(b)?.distance_from(a)
    }

    /// The path as a polyline from a to b (inclusive).
    pub fn path(&self, a: [f32; 2], b: [f32; 2]) -> Option<Vec<[f32; 2]>> {
        if !self.is_free(a) {
            return None;
        }
        self.distance_field(b)?.path_from(a)
    }

    /// Precomputes distances from `goal` to every graph vertex; then `field.distance_from(p)` is fast.
    /// None when `goal` is not free.
    pub fn distance_field(&self, goal: [f32; 2]) -> Option<DistanceField<'_>> {
        let g = to64(goal);
        if !self.is_free64(g) {
            return None;
        }
        let r = self.radius;
        let mut cache = Blockers::default();
        let mut tangents = Vec::new();
        for ci in 0..self.circles.len() {
            for (interval, phi, pos) in self.tangents_from(g, ci).into_iter().flatten() {
                if !self.blocked(g, pos, &mut cache) {
                    tangents.push(GoalTangent {
                        interval,
                        phi,
                        dist: (pos - g).norm(),
                    });
                }
            }
        }
        tangents.sort_by(|a, b| a.interval.cmp(&b.interval).then(a.phi.total_cmp(&b.phi)));
        let mut goal_start = vec![0u32; self.intervals.len() + 1];
        for t in &tangents {
            goal_start[t.interval as usize + 1] += 1;
        }
        for k in 0..self.intervals.len() {
            goal_start[k + 1] += goal_start[k];
        }

        let n = self.nodes.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut pred = vec![Pred::None; n];
        let mut heap = BinaryHeap::new();
        for (k, t) in tangents.iter().enumerate() {
            let iv = &self.intervals[t.interval as usize];
            let (first, end) = (iv.nodes[0] as usize, iv.nodes[1] as usize);
            let split = first + self.nodes[first..end].partition_point(|nd| nd.phi < t.phi);
            for m in [split.wrapping_sub(1), split] {
                if m >= first && m < end {
                    let d = t.dist + r * (self.nodes[m].phi - t.phi).abs();
                    if d < dist[m] {
                        dist[m] = d;
                        pred[m] = Pred::Goal(k as u32);
                        heap.push(MinItem { key: d, id: m as u32 });
                    }
                }
            }
        }
        while let Some(MinItem { key, id }) = heap.pop() {
            let u = id as usize;
            if key > dist[u] {
                continue;
            }
            let here = self.nodes[u];
            let mut relax = |v: usize, len: f64, heap: &mut BinaryHeap<MinItem>| {
                let d = key + len;
                if d < dist[v] {
                    dist[v] = d;
                    pred[v] = Pred::Node(u as u32);
                    heap.push(MinItem { key: d, id: v as u32 });
                }
            };
            for &(v, len) in &self.adj[self.adj_start[u] as usize..self.adj_start[u + 1] as usize] {
                relax(v as usize, len, &mut heap);
            }
            for v in [u.wrapping_sub(1), u + 1] {
                if v < n && self.nodes[v].interval == here.interval {
                    relax(v, r * (self.nodes[v].phi - here.phi).abs(), &mut heap);
                }
            }
        }

        let mut circle_min = vec![f64::INFINITY; self.circles.len()];
        for (nd, &d) in self.nodes.iter().zip(&dist) {
            let c = self.intervals[nd.interval as usize].circle as usize;
            circle_min[c] = circle_min[c].min(d);
        }
        for t in &tangents {
            let c = self.intervals[t.interval as usize].circle as usize;
            circle_min[c] = circle_min[c].min(t.dist);
        }
        let box_min = self
            .box_circles
            .iter()
            .map(|&[a, b]| {
                circle_min[a as usize..b as usize]
                    .iter()
                    .fold(f64::INFINITY, |m, &d| m.min(d))
            })
            .collect();
        Some(DistanceField {
            map: self,
            goal: g,
            dist,
            pred,
            tangents,
            goal_start,
            box_min,
        })
    }

    fn is_free64(&self, p: P) -> bool {
        if !self.free_box.inflated(EPS).contains(p.into()) {
            return false;
        }
        let thr = self.radius - EPS;
        let t2 = thr * thr;
        self.grid
            .items(self.grid.ix(p[0]), self.grid.iz(p[1]))
            .iter()
            .all(|&k| self.boxes[k as usize].distance_squared_to(p.into()) >= t2)
    }

    /// The first box (in grid order along the segment) closer than `r - EPS` to the segment.
    fn first_hit(&self, a: P, b: P) -> Option<u32> {
        let g = &self.grid;
        let thr = self.radius - EPS;
        let (mut i, mut j) = (g.ix(a[0]) as i64, g.iz(a[1]) as i64);
        let setup = |a: f64, d: f64, origin: f64, i: i64| -> (i64, f64, f64) {
            if d > 0.0 {
                (1, (origin + (i + 1) as f64 * g.cell - a) / d, g.cell / d)
            } else if d < 0.0 {
                (-1, (origin + i as f64 * g.cell - a) / d, -g.cell / d)
            } else {
                (0, f64::INFINITY, f64::INFINITY)
            }
        };
        let (si, mut tx, dtx) = setup(a[0], b[0] - a[0], g.origin[0], i);
        let (sj, mut tz, dtz) = setup(a[1], b[1] - a[1], g.origin[1], j);
        for _ in 0..g.nx + g.nz + 2 {
            for &k in g.items(i as usize, j as usize) {
                if segment_near_box(a, b, &self.boxes[k as usize], thr) {
                    return Some(k);
                }
            }
            if tx > 1.0 && tz > 1.0 {
                break;
            }
            if tx < tz {
                i += si;
                tx += dtx;
            } else {
                j += sj;
                tz += dtz;
            }
            if i < 0 || j < 0 || i >= g.nx as i64 || j >= g.nz as i64 {
                break;
            }
        }
        None
    }

    /// Whether the segment `a`-`b` leaves free space (`a`, `b` free: the shrunk bounds are convex).
    fn blocked(&self, a: P, b: P, cache: &mut Blockers) -> bool {
        let thr = self.radius - EPS;
        if cache.items[..cache.len]
            .iter()
            .any(|&k| segment_near_box(a, b, &self.boxes[k as usize], thr))
        {
            return true;
        }
        match self.first_hit(a, b) {
            Some(k) => {
                cache.push(k);
                true
            }
            None => false,
        }
    }

    /// The free quarter-arc intervals of the corner circle of box `own` at `centre`.
    fn free_arc(&self, own: usize, centre: P, sign: V) -> Vec<(f64, f64)> {
        let r = self.radius;
        let local = |b: &Aabb| -> [f64; 4] {
            let (x0, x1) = if sign[0] > 0.0 {
                (b.min[0] - centre[0], b.max[0] - centre[0])
            } else {
                (centre[0] - b.max[0], centre[0] - b.min[0])
            };
            let (z0, z1) = if sign[1] > 0.0 {
                (b.min[1] - centre[1], b.max[1] - centre[1])
            } else {
                (centre[1] - b.max[1], centre[1] - b.min[1])
            };
            [x0 / r, x1 / r, z0 / r, z1 / r]
        };
        let s = local(&self.free_box.inflated(EPS));
        let (lo, hi) = arc_in_box(s[0], s[1], s[2], s[3]);
        if lo > hi {
            return Vec::new();
        }
        // Blocked where the distance to another box is below r' = r - EPS: the box grown by r' along
        // x, along z, and the four corner discs of radius r' (all open), in units of r.
        let rr = (r - EPS) / r;
        let near = Aabb::new(centre[0], centre[1], centre[0], centre[1]).inflated(2.0 * r);
        let mut blocked = Vec::new();
        for (k, b) in self.boxes.iter().enumerate() {
            if k == own || !b.overlaps(&near) {
                continue;
            }
            let [x0, x1, z0, z1] = local(b);
            for (a0, a1, b0, b1) in [(x0 - rr, x1 + rr, z0, z1), (x0, x1, z0 - rr, z1 + rr)] {
                let (l, h) = arc_in_box(a0, a1, b0, b1);
                if l < h {
                    blocked.push((l, h));
                }
            }
            for c in [V::new(x0, z0), V::new(x0, z1), V::new(x1, z0), V::new(x1, z1)] {
                let m = c.norm();
                if m < 1e-12 {
                    continue;
                }
                // |e(phi) - c| < rr  <=>  cos(phi - beta) > (1 + m^2 - rr^2) / (2 m).
                let ratio = (1.0 + m * m - rr * rr) / (2.0 * m);
                if ratio >= 1.0 {
                    continue;
                }
                if ratio <= -1.0 {
                    blocked.push((f64::NEG_INFINITY, f64::INFINITY));
                    continue;
                }
                let alpha = ratio.acos();
                let beta = c[1].atan2(c[0]);
                for shift in [-TAU, 0.0, TAU] {
                    let (l, h) = (beta - alpha + shift, beta + alpha + shift);
                    if h > lo && l < hi {
                        blocked.push((l, h));
                    }
                }
            }
        }
        subtract(lo, hi, blocked)
    }

    fn build_circles(&mut self) {
        for k in 0..self.boxes.len() {
            let b = self.boxes[k];
            let first_circle = self.circles.len() as u32;
            for (centre, sign) in [
                (P::from(b.max), V::new(1.0, 1.0)),
                (P::new(b.min[0], b.max[1]), V::new(-1.0, 1.0)),
                (P::from(b.min), V::new(-1.0, -1.0)),
                (P::new(b.max[0], b.min[1]), V::new(1.0, -1.0)),
            ] {
                let arcs = self.free_arc(k, centre, sign);
                if arcs.is_empty() {
                    continue;
                }
                let ci = self.circles.len() as u32;
                let first = self.intervals.len() as u32;
                for (lo, hi) in arcs {
                    self.intervals.push(Interval {
                        circle: ci,
                        lo,
                        hi,
                        nodes: [0, 0],
                    });
                }
                self.circles.push(Circle {
                    centre,
                    sign,
                    intervals: [first, self.intervals.len() as u32],
                });
            }
            self.box_circles.push([first_circle, self.circles.len() as u32]);
        }
    }

    /// The tangent point of circle `ci` with outward normal `n` (world frame, unit), if it lies on a
    /// free arc (within `ANG_TOL`, then clamped onto it): (interval, angle, position).
    fn touch(&self, ci: usize, n: V) -> Option<(u32, f64, P)> {
        let c = &self.circles[ci];
        let (lx, lz) = (c.sign[0] * n[0], c.sign[1] * n[1]);
        if lx < -ANG_TOL || lz < -ANG_TOL {
            return None;
        }
        let phi = lz.max(0.0).atan2(lx.max(0.0));
        (c.intervals[0]..c.intervals[1]).find_map(|k| {
            let iv = &self.intervals[k as usize];
            (phi >= iv.lo - ANG_TOL && phi <= iv.hi + ANG_TOL).then(|| {
                let phi = phi.clamp(iv.lo, iv.hi);
                (k, phi, c.point(phi, self.radius))
            })
        })
    }

    /// The two tangent points from the free point `p` to circle `ci` that lie on free arcs.
    fn tangents_from(&self, p: P, ci: usize) -> [Option<(u32, f64, P)>; 2] {
        let v = p - self.circles[ci].centre;
        let d = v.norm();
        if d < 1e-12 {
            return [None, None];
        }
        let u = v / d;
        let c = (self.radius / d).min(1.0);
        let s = (1.0 - c * c).max(0.0).sqrt();
        let perp = V::new(-u[1], u[0]);
        [1.0, -1.0].map(|sg| {
            self.touch(
                ci,
                V::new(c * u[0] + sg * s * perp[0], c * u[1] + sg * s * perp[1]),
            )
        })
    }

    /// Why this graph holds a shortest path: free space is closed and bounded by straight edges (the
    /// shrunk bounds, the grown rectangles' faces) and circle arcs (their corners). A shortest path
    /// is straight wherever it is off the boundary, cannot bend at a concave boundary point (where
    /// two grown rectangles or a rectangle and the bounds meet, free space forms a pocket) nor along
    /// a straight edge, so it bends only on corner arcs, which it follows and leaves tangentially.
    /// Each straight piece between two arcs is thus a common tangent of two corner circles (a face
    /// run is the tangent of its two end circles), and the pieces at the ends are tangents from the
    /// end points: exactly the edges built here and in the queries.
    fn build_edges(&mut self) {
        let r = self.radius;
        let nc = self.circles.len();
        let mut raw: Vec<Node> = Vec::new();
        let mut edges: Vec<(u32, u32, f64)> = Vec::new();
        let mut cache = Blockers::default();
        for i in 0..nc {
            let oi = self.circles[i].centre;
            for j in i + 1..nc {
                let w = self.circles[j].centre - oi;
                let d = w.norm();
                if d < 1e-9 {
                    continue;
                }
                let u = w / d;
                let perp = V::new(-u[1], u[0]);
                let mut normals = [(V::zeros(), V::zeros()); 4];
                let mut count = 0;
                for sg in [1.0, -1.0] {
                    let n = V::new(sg * perp[0], sg * perp[1]);
                    normals[count] = (n, n);
                    count += 1;
                }
                let c = 2.0 * r / d;
                if c <= 1.0 + 1e-12 {
                    let c = c.min(1.0);
                    let s = (1.0 - c * c).max(0.0).sqrt();
                    for sg in [1.0, -1.0] {
                        let n = V::new(c * u[0] + sg * s * perp[0], c * u[1] + sg * s * perp[1]);
                        normals[count] = (n, -n);
                        count += 1;
                    }
                }
                for &(ni, nj) in &normals[..count] {
                    let Some(ti) = self.touch(i, ni) else {
                        continue;
                    };
                    let Some(tj) = self.touch(j, nj) else {
                        continue;
                    };
                    if self.blocked(ti.2, tj.2, &mut cache) {
                        continue;
                    }
                    let a = raw.len() as u32;
                    for t in [ti, tj] {
                        raw.push(Node {
                            interval: t.0,
                            phi: t.1,
                            pos: t.2,
                        });
                    }
                    edges.push((a, a + 1, (tj.2 - ti.2).norm()));
                }
            }
        }
        let mut order: Vec<u32> = (0..raw.len() as u32).collect();
        order.sort_by(|&a, &b| {
            let (x, y) = (&raw[a as usize], &raw[b as usize]);
            x.interval.cmp(&y.interval).then(x.phi.total_cmp(&y.phi))
        });
        let mut rank = vec![0u32; raw.len()];
        for (k, &o) in order.iter().enumerate() {
            rank[o as usize] = k as u32;
        }
        self.nodes = order.iter().map(|&o| raw[o as usize]).collect();
        let mut k = 0;
        for (ii, iv) in self.intervals.iter_mut().enumerate() {
            let first = k;
            while k < self.nodes.len() && self.nodes[k].interval as usize == ii {
                k += 1;
            }
            iv.nodes = [first as u32, k as u32];
        }
        let n = self.nodes.len();
        let mut start = vec![0u32; n + 1];
        for &(a, b, _) in &edges {
            start[rank[a as usize] as usize + 1] += 1;
            start[rank[b as usize] as usize + 1] += 1;
        }
        for k in 0..n {
            start[k + 1] += start[k];
        }
        let mut fill = start.clone();
        let mut adj = vec![(0u32, 0.0); 2 * edges.len()];
        for &(a, b, len) in &edges {
            let (a, b) = (rank[a as usize], rank[b as usize]);
            adj[fill[a as usize] as usize] = (b, len);
            fill[a as usize] += 1;
            adj[fill[b as usize] as usize] = (a, len);
            fill[b as usize] += 1;
        }
        self.adj_start = start;
        self.adj = adj;
    }

    /// Appends the points of the arc of interval `iv` from `phi0` to `phi1` (the end included).
    fn push_arc(&self, out: &mut Vec<P>, iv: u32, phi0: f64, phi1: f64) {
        let r = self.radius;
        let circle = &self.circles[self.intervals[iv as usize].circle as usize];
        let step = MAX_ARC_STEP.min((8.0 * ARC_SAGITTA / r).sqrt());
        let pieces = ((phi1 - phi0).abs() / step).ceil().clamp(1.0, 4096.0) as usize;
        for k in 1..=pieces {
            let phi = if k == pieces {
                phi1
            } else {
                phi0 + (phi1 - phi0) * k as f64 / pieces as f64
            };
            out.push(circle.point(phi, r));
        }
    }
}

/// How Dijkstra reached a node.
#[derive(Debug, Clone, Copy)]
enum Pred {
    None,
    /// From another node (along an arc when on the same interval, else a segment).
    Node(u32),
    /// Along an arc from a tangent point of the goal.
    Goal(u32),
}

/// A tangent from the goal to a free arc.
#[derive(Debug, Clone, Copy)]
struct GoalTangent {
    interval: u32,
    phi: f64,
    dist: f64,
}

/// Where a query's tangent point continues: to a node or to a goal tangent, along the arc.
#[derive(Debug, Clone, Copy)]
enum Target {
    Node(u32),
    Goal(u32),
}

/// The best first step of a query.
#[derive(Debug, Clone, Copy)]
enum Best {
    Direct(f64),
    Via {
        key: f64,
        interval: u32,
        phi: f64,
        pos: P,
        target: Target,
    },
}

/// Geodesic distances from every graph node to one goal.
pub struct DistanceField<'a> {
    map: &'a GeodesicMap,
    goal: P,
    dist: Vec<f64>,
    pred: Vec<Pred>,
    tangents: Vec<GoalTangent>,
    goal_start: Vec<u32>,
    /// Per box, the smallest goal distance of a node (or goal tangent) on its corner circles.
    box_min: Vec<f64>,
}

impl fmt::Debug for DistanceField<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DistanceField")
            .field("goal", &self.goal)
            .field("nodes", &self.dist.len())
            .field("reached", &self.dist.iter().filter(|d| d.is_finite()).count())
            .field("goal_tangents", &self.tangents.len())
            .finish()
    }
}

impl DistanceField<'_> {
    /// The goal this field measures to.
    pub fn goal(&self) -> [f32; 2] {
        to32(self.goal)
    }

    /// Geodesic distance from `p` to the goal; None when `p` is not free or cannot reach the goal.
    pub fn distance_from(&self, p: [f32; 2]) -> Option<f32> {
        match self.best(to64(p))? {
            Best::Direct(d) => Some(d as f32),
            Best::Via { key, .. } => Some(key as f32),
        }
    }

    /// The shortest path from `p` to the goal as a polyline (both ends included, arcs sampled).
    pub fn path_from(&self, p: [f32; 2]) -> Option<Vec<[f32; 2]>> {
        let m = self.map;
        let p64 = to64(p);
        let mut pts = vec![p64];
        if let Best::Via {
            interval,
            phi,
            pos,
            target,
            ..
        } = self.best(p64)?
        {
            pts.push(pos);
            let mut node = match target {
                Target::Goal(k) => {
                    m.push_arc(&mut pts, interval, phi, self.tangents[k as usize].phi);
                    None
                }
                Target::Node(n) => {
                    m.push_arc(&mut pts, interval, phi, m.nodes[n as usize].phi);
                    Some(n as usize)
                }
            };
            let mut guard = m.nodes.len() + 1;
            while let Some(n) = node {
                guard = guard.checked_sub(1)?;
                let here = m.nodes[n];
                node = match self.pred[n] {
                    Pred::None => return None,
                    Pred::Goal(k) => {
                        m.push_arc(&mut pts, here.interval, here.phi, self.tangents[k as usize].phi);
                        None
                    }
                    Pred::Node(v) => {
                        let next = m.nodes[v as usize];
                        if next.interval == here.interval {
                            m.push_arc(&mut pts, here.interval, here.phi, next.phi);
                        } else {
                            pts.push(next.pos);
                        }
                        Some(v as usize)
                    }
                };
            }
        }
        pts.push(self.goal);
        let mut out: Vec<[f32; 2]> = Vec::with_capacity(pts.len());
        out.push(p);
        for q in &pts[1..] {
            let q = to32(*q);
            if out.last() != Some(&q) {
                out.push(q);
            }
        }
        if out.len() == 1 {
            out.push(p);
        }
        Some(out)
    }

    /// The cheapest continuation from angle `phi` of interval `iv` to the goal: (length, target).
    fn continue_on(&self, iv: u32, phi: f64) -> Option<(f64, Target)> {
        let m = self.map;
        let r = m.radius;
        let interval = &m.intervals[iv as usize];
        let (first, end) = (interval.nodes[0] as usize, interval.nodes[1] as usize);
        let split = first + m.nodes[first..end].partition_point(|nd| nd.phi < phi);
        let mut best: Option<(f64, Target)> = None;
        let mut offer = |d: f64, t: Target| {
            if d.is_finite() && best.is_none_or(|(b, _)| d < b) {
                best = Some((d, t));
            }
        };
        // By the triangle inequality along the arc, the nearest node on each side is enough.
        for n in [split.wrapping_sub(1), split] {
            if n >= first && n < end {
                offer(
                    r * (m.nodes[n].phi - phi).abs() + self.dist[n],
                    Target::Node(n as u32),
                );
            }
        }
        for k in self.goal_start[iv as usize]..self.goal_start[iv as usize + 1] {
            let t = &self.tangents[k as usize];
            offer(r * (t.phi - phi).abs() + t.dist, Target::Goal(k));
        }
        best
    }

    /// The first step of the shortest path from `p`: straight to the goal, or a tangent to a circle.
    /// Candidates come in order of their exact path length; the first visible one is optimal.
    fn best(&self, p: P) -> Option<Best> {
        let m = self.map;
        if !m.is_free64(p) {
            return None;
        }
        let mut cache = Blockers::default();
        if !m.blocked(p, self.goal, &mut cache) {
            return Some(Best::Direct((self.goal - p).norm()));
        }
        // Lower bound per box: a tangent from p to one of its corner circles is at least as long as
        // sqrt(dist(p, box)^2 - r^2) (less a clamping slack), then the best goal distance on the box.
        let r2 = m.radius * m.radius;
        let slack = m.radius * ANG_TOL + 1e-9;
        let lower: Vec<MinItem> = self
            .box_min
            .iter()
            .zip(&m.boxes)
            .enumerate()
            .filter(|(_, (bm, _))| bm.is_finite())
            .map(|(k, (bm, b))| MinItem {
                key: (b.distance_squared_to(p.into()) - r2).max(0.0).sqrt() + bm - slack,
                id: k as u32,
            })
            .collect();
        let mut boxes = BinaryHeap::from(lower);
        let mut cands: Vec<Best> = Vec::new();
        let mut heap: BinaryHeap<MinItem> = BinaryHeap::new();
        loop {
            let next = boxes.peek().map_or(f64::INFINITY, |c| c.key);
            while heap.peek().is_some_and(|c| c.key <= next) {
                let id = heap.pop()?.id;
                let cand = cands[id as usize];
                if let Best::Via { pos, .. } = cand
                    && !m.blocked(p, pos, &mut cache)
                {
                    return Some(cand);
                }
            }
            let k = boxes.pop()?.id as usize;
            // Skip a box whose grown box lies in the shadow of a recent blocker seen from p: the
            // shadow of a convex set is convex, so its four corners decide.
            let grown = m.boxes[k].inflated(m.radius);
            if cache.items[..cache.len].iter().any(|&w| {
                w as usize != k
                    && grown
                        .corners()
                        .iter()
                        .all(|&c| segment_meets_box(p, c.into(), &m.boxes[w as usize]))
            }) {
                continue;
            }
            let [first, end] = m.box_circles[k];
            for ci in first..end {
                for (interval, phi, pos) in m.tangents_from(p, ci as usize).into_iter().flatten() {
                    if let Some((rest, target)) = self.continue_on(interval, phi) {
                        let key = (pos - p).norm() + rest;
                        heap.push(MinItem {
                            key,
                            id: cands.len() as u32,
                        });
                        cands.push(Best::Via {
                            key,
                            interval,
                            phi,
                            pos,
                            target,
                        });
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn path_length(path: &[[f32; 2]]) -> f64 {
        path.windows(2).map(|w| (to64(w[1]) - to64(w[0])).norm()).sum()
    }

    /// The path starts at `a`, ends at `b`, stays free (1e-4 m) and is as long as `d`.
    fn check_path(map: &GeodesicMap, path: &[[f32; 2]], a: [f32; 2], b: [f32; 2], d: f32) {
        assert_eq!(path.first(), Some(&a));
        assert_eq!(path.last(), Some(&b));
        let len = path_length(path);
        let d = f64::from(d);
        assert!(
            (len - d).abs() <= 1e-4 * d + 1e-4,
            "path length {len} vs distance {d}"
        );
        assert!(
            len <= d + 1e-4,
            "a polyline of chords cannot be longer than the geodesic"
        );
        for w in path.windows(2) {
            let (p, q) = (to64(w[0]), to64(w[1]));
            let steps = ((q - p).norm() / 0.005).ceil().max(1.0) as usize;
            for k in 0..=steps {
                let t = k as f64 / steps as f64;
                let s = [
                    (p[0] + t * (q[0] - p[0])) as f32,
                    (p[1] + t * (q[1] - p[1])) as f32,
                ];
                assert!(
                    map.clearance(s) >= -1e-4,
                    "path point {s:?} collides: {}",
                    map.clearance(s)
                );
            }
        }
    }

    #[test]
    fn empty_room_is_euclidean() {
        let map = GeodesicMap::new(Rect::new(0.0, 0.0, 5.0, 4.0), &[], 0.2);
        let (a, b) = ([0.3, 0.4], [4.6, 3.7]);
        let d = map.distance(a, b).unwrap();
        assert!((f64::from(d) - (to64(b) - to64(a)).norm()).abs() < 1e-5);
        assert_eq!(map.path(a, b).unwrap(), vec![a, b]);
        assert_eq!(map.distance(a, a), Some(0.0));
        // Too close to the outer wall.
        assert_eq!(map.distance([0.1, 2.0], b), None);
        assert_eq!(map.distance(a, [5.5, 2.0]), None);
        assert!(map.distance_field([4.9, 2.0]).is_none());
    }

    /// Around one box: tangent, arc, the top face, arc, tangent; the exact length by hand.
    #[test]
    fn one_box_matches_the_analytic_path() {
        let r = 0.2_f64;
        let b = Rect::new(-0.5, -0.5, 0.5, 0.5);
        let map = GeodesicMap::new(Rect::new(-4.0, -4.0, 4.0, 4.0), &[b], r as f32);
        let (a, g) = ([-2.0_f32, 0.0], [2.0_f32, 0.0]);
        // From a = (-2, 0) to the top-left corner o = (-0.5, 0.5): tangent length sqrt(d^2 - r^2);
        // the tangent point's normal is at angle atan2(a - o) - acos(r / d) (measured from +x, turned
        // towards the top), and the arc runs from there down to the top normal at 90 degrees.
        let v = V::new(-2.0 - -0.5, 0.0 - 0.5);
        let d = v.norm();
        let normal_angle = v[1].atan2(v[0]).rem_euclid(TAU) - (r / d).acos();
        let arc = normal_angle - FRAC_PI_2;
        assert!(arc > 0.0 && arc < FRAC_PI_2);
        let exact = 2.0 * (d * d - r * r).sqrt() + 2.0 * r * arc + 1.0;
        let ours = f64::from(map.distance(a, g).unwrap());
        assert!(ours >= exact - 1e-5, "{ours} < exact {exact}");
        assert!(ours <= exact * (1.0 + 1e-5), "{ours} vs exact {exact}");
        let path = map.path(a, g).unwrap();
        check_path(&map, &path, a, g, ours as f32);
        // The same from the goal's field, and symmetric.
        let field = map.distance_field(g).unwrap();
        assert!((f64::from(field.distance_from(a).unwrap()) - ours).abs() < 1e-5);
        assert!((f64::from(map.distance(g, a).unwrap()) - ours).abs() < 1e-5);
        // Inside the box, and inside its grown margin.
        assert_eq!(map.distance([0.0, 0.0], g), None);
        assert_eq!(map.distance([0.65, 0.0], g), None);
        assert_eq!(map.distance(a, [0.0, 0.69]), None);
        assert!(map.distance(a, [0.0, 0.71]).is_some());
        assert!(!map.is_free([0.0, 0.69]) && map.is_free([0.0, 0.71]));
    }

    fn wall_with_door(gap: f32) -> Vec<Rect> {
        vec![
            Rect::new(0.0, 1.95, 1.5, 2.05),
            Rect::new(1.5 + gap, 1.95, 4.0, 2.05),
        ]
    }

    #[test]
    fn narrow_door_is_closed_and_wide_door_open() {
        let bounds = Rect::new(0.0, 0.0, 4.0, 4.0);
        let narrow = GeodesicMap::new(bounds, &wall_with_door(0.35), 0.2);
        assert_eq!(narrow.distance([1.7, 1.0], [1.7, 3.0]), None);
        assert!(narrow.path([1.7, 1.0], [1.7, 3.0]).is_none());
        assert!(narrow.distance([0.5, 1.0], [3.0, 0.5]).is_some());
        // Exactly 2r wide: the robot just fits.
        let tight = GeodesicMap::new(bounds, &wall_with_door(0.4), 0.2);
        let d = tight.distance([1.7, 1.0], [1.7, 3.0]).unwrap();
        assert!((d - 2.0).abs() < 1e-4, "{d}");

        let wide = GeodesicMap::new(bounds, &wall_with_door(0.6), 0.2);
        // Straight through the middle of the door.
        let d = wide.distance([1.8, 1.0], [1.8, 3.0]).unwrap();
        assert!((d - 2.0).abs() < 1e-5, "{d}");
        // From the far left below to the far right above: must pass the door.
        let (a, b) = ([0.4, 0.4], [3.6, 3.6]);
        let d = wide.distance(a, b).unwrap();
        let path = wide.path(a, b).unwrap();
        check_path(&wide, &path, a, b, d);
        assert!(path.windows(2).any(|w| {
            let (p, q) = (w[0], w[1]);
            (p[1] - 2.0) * (q[1] - 2.0) <= 0.0 && {
                let t = (2.0 - p[1]) / (q[1] - p[1]);
                let x = p[0] + t * (q[0] - p[0]);
                (1.69..=1.91).contains(&x)
            }
        }));
        // Lower bound: via the door's corner discs, the path is longer than the straight line.
        assert!(f64::from(d) > (to64(b) - to64(a)).norm());
    }

    #[test]
    fn ends_inside_obstacles_are_none() {
        let bounds = Rect::new(0.0, 0.0, 4.0, 4.0);
        let boxes = [Rect::new(1.0, 1.0, 2.0, 2.0)];
        let map = GeodesicMap::new(bounds, &boxes, 0.25);
        assert_eq!(map.distance([1.5, 1.5], [3.5, 3.5]), None);
        assert_eq!(map.distance([3.5, 3.5], [1.5, 1.5]), None);
        assert_eq!(map.distance([0.8, 1.5], [3.5, 3.5]), None);
        assert!(map.path([1.5, 1.5], [3.5, 3.5]).is_none());
        assert!(map.distance_field([1.5, 2.1]).is_none());
        let field = map.distance_field([3.5, 3.5]).unwrap();
        assert_eq!(field.distance_from([1.5, 1.5]), None);
        assert!(field.path_from([2.2, 1.5]).is_none());
        assert!(field.distance_from([0.5, 0.5]).is_some());
    }

    #[test]
    fn enclosed_region_is_unreachable() {
        let bounds = Rect::new(0.0, 0.0, 6.0, 6.0);
        let ring = [
            Rect::new(2.0, 2.0, 4.0, 2.1),
            Rect::new(2.0, 3.9, 4.0, 4.0),
            Rect::new(2.0, 2.0, 2.1, 4.0),
            Rect::new(3.9, 2.0, 4.0, 4.0),
        ];
        let map = GeodesicMap::new(bounds, &ring, 0.15);
        assert!(map.is_free([3.0, 3.0]));
        assert_eq!(map.distance([3.0, 3.0], [1.0, 1.0]), None);
        assert_eq!(map.distance([1.0, 1.0], [3.0, 3.0]), None);
        assert!(map.distance([3.0, 3.0], [3.2, 2.8]).is_some());
        // Around the ring from one side to the other.
        let d = map.distance([3.0, 1.0], [3.0, 5.0]).unwrap();
        let path = map.path([3.0, 1.0], [3.0, 5.0]).unwrap();
        check_path(&map, &path, [3.0, 1.0], [3.0, 5.0], d);
        assert!(d > 4.0 + 2.0 * 0.15);
    }

    /// Touching and overlapping boxes, a zero-width wall and a corner pinch exactly 2r wide.
    #[test]
    fn degenerate_layouts() {
        let bounds = Rect::new(0.0, 0.0, 6.0, 4.0);
        let boxes = [
            Rect::new(1.0, 1.0, 2.0, 2.0),
            Rect::new(2.0, 1.0, 3.0, 2.0),
            Rect::new(2.5, 1.5, 3.5, 2.5),
            Rect::new(4.5, 0.0, 4.5, 3.0),
        ];
        let map = GeodesicMap::new(bounds, &boxes, 0.2);
        for (a, b) in [
            ([0.5, 1.5], [3.8, 1.0]),
            ([0.5, 0.5], [5.5, 0.5]),
            ([3.0, 3.5], [1.5, 0.5]),
        ] {
            let d = map.distance(a, b).unwrap();
            let path = map.path(a, b).unwrap();
            check_path(&map, &path, a, b, d);
            let back = map.distance(b, a).unwrap();
            assert!((d - back).abs() < 1e-4, "{d} vs {back}");
        }
        // Two boxes meeting diagonally with a gap of exactly 2r between their corners.
        let s = 0.4 / 2f32.sqrt();
        let pinch = [
            Rect::new(1.0, 1.0, 2.0, 2.0),
            Rect::new(2.0 + s, 2.0 + s, 3.0, 3.0),
        ];
        let map = GeodesicMap::new(Rect::new(0.0, 0.0, 4.0, 4.0), &pinch, 0.2);
        let (a, b) = ([2.1 + s, 1.0], [1.0, 2.1 + s]);
        let d = map.distance(a, b).unwrap();
        check_path(&map, &map.path(a, b).unwrap(), a, b, d);
    }

    #[test]
    fn field_agrees_with_distance() {
        let bounds = Rect::new(0.0, 0.0, 8.0, 6.0);
        let boxes = [
            Rect::new(1.0, 1.0, 2.5, 1.6),
            Rect::new(3.0, 0.0, 3.2, 4.5),
            Rect::new(4.5, 2.0, 6.0, 2.4),
            Rect::new(5.0, 3.5, 5.6, 6.0),
            Rect::new(6.5, 0.8, 7.2, 1.5),
        ];
        let map = GeodesicMap::new(bounds, &boxes, 0.18);
        let goal = [7.5, 5.5];
        let field = map.distance_field(goal).unwrap();
        assert_eq!(field.goal(), goal);
        for p in [
            [0.5, 0.5],
            [1.5, 2.5],
            [2.5, 5.5],
            [4.0, 1.0],
            [6.5, 3.0],
            [7.6, 0.3],
        ] {
            let d = field.distance_from(p).unwrap();
            assert_eq!(map.distance(p, goal), Some(d));
            let back = map.distance(goal, p).unwrap();
            assert!((d - back).abs() < 1e-4);
            let path = field.path_from(p).unwrap();
            check_path(&map, &path, p, goal, d);
        }
    }

    /// Four rooms with doors and furniture: every answer agrees with the grid reference.
    #[test]
    fn small_house_matches_the_grid() {
        let bounds = Rect::new(0.0, 0.0, 6.0, 6.0);
        let t = 0.05;
        let boxes = [
            // Outer walls.
            Rect::new(0.0, 0.0, 6.0, t),
            Rect::new(0.0, 6.0 - t, 6.0, 6.0),
            Rect::new(0.0, 0.0, t, 6.0),
            Rect::new(6.0 - t, 0.0, 6.0, 6.0),
            // Inner walls along x = 3 and z = 3, each with a 0.8 m door.
            Rect::new(3.0 - t, 0.0, 3.0 + t, 1.0),
            Rect::new(3.0 - t, 1.8, 3.0 + t, 4.2),
            Rect::new(3.0 - t, 5.0, 3.0 + t, 6.0),
            Rect::new(0.0, 3.0 - t, 1.9, 3.0 + t),
            Rect::new(2.7, 3.0 - t, 3.8, 3.0 + t),
            Rect::new(4.6, 3.0 - t, 6.0, 3.0 + t),
            // Furniture, some against walls, one pair touching.
            Rect::new(0.6, 0.6, 1.8, 1.4),
            Rect::new(1.8, 0.9, 2.3, 1.4),
            Rect::new(4.0, 0.3, 5.5, 0.9),
            Rect::new(3.6, 1.6, 4.1, 2.1),
            Rect::new(0.3, 4.0, 0.9, 5.7),
            Rect::new(1.6, 4.2, 2.4, 4.8),
            Rect::new(4.2, 4.0, 5.2, 4.6),
        ];
        let r = 0.18;
        let map = GeodesicMap::new(bounds, &boxes, r);
        let pairs = [
            ([0.5, 0.3], [5.5, 5.5]),
            ([1.2, 2.2], [4.8, 1.5]),
            ([0.5, 3.5], [2.5, 5.5]),
            ([5.5, 3.5], [1.0, 2.5]),
        ];
        for (a, b) in pairs {
            let ours = map.distance(a, b).unwrap();
            let path = map.path(a, b).unwrap();
            check_path(&map, &path, a, b, ours);
            let g = grid_reference(bounds, &boxes, f64::from(r), to64(a), to64(b), 0.02).unwrap();
            let o = f64::from(ours);
            assert!(o <= g + 1e-4 && o >= g / 1.03 - 0.03, "ours {o} vs grid {g}");
            assert!((map.distance(b, a).unwrap() - ours).abs() < 1e-4);
        }
    }

    /// An independent reference: Dijkstra on a grid of cell centres, 16-connected, each move and the
    /// links of the end points to nearby cells checked exactly. Every grid path is a true free path, so
    /// the reference is >= the geodesic; 16-connected moves overestimate by at most ~2.7%.
    fn grid_reference(bounds: Rect, boxes: &[Rect], r: f64, a: P, b: P, h: f64) -> Option<f64> {
        let boxes: Vec<Aabb> = boxes.iter().filter_map(normalised_box).collect();
        let inner = normalised_box(&bounds).unwrap().inflated(-r);
        let point_free =
            |p: P| inner.contains(p.into()) && boxes.iter().all(|bx| bx.distance_to(p.into()) >= r);
        // Liang-Barsky clipping of the segment to each box's x- and z-grown boxes, plus the corner
        // discs: a different formulation from the one under test.
        let clip = |p: P, q: P, bx: &Aabb| -> bool {
            let d = q - p;
            let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
            for k in 0..2 {
                if d[k].abs() < 1e-15 {
                    if p[k] <= bx.min[k] || p[k] >= bx.max[k] {
                        return false;
                    }
                } else {
                    let (mut u, mut v) = ((bx.min[k] - p[k]) / d[k], (bx.max[k] - p[k]) / d[k]);
                    if u > v {
                        std::mem::swap(&mut u, &mut v);
                    }
                    t0 = t0.max(u);
                    t1 = t1.min(v);
                }
            }
            t0 < t1
        };
        let seg_free = |p: P, q: P| {
            boxes.iter().all(|bx| {
                let gx = Aabb::new(bx.min[0] - r, bx.min[1], bx.max[0] + r, bx.max[1]);
                let gz = Aabb::new(bx.min[0], bx.min[1] - r, bx.max[0], bx.max[1] + r);
                !clip(p, q, &gx)
                    && !clip(p, q, &gz)
                    && bx
                        .corners()
                        .iter()
                        .all(|&c| segment_point_dist2(p, q, c.into()).sqrt() >= r - 1e-9)
            })
        };
        if !point_free(a) || !point_free(b) {
            return None;
        }
        if seg_free(a, b) {
            return Some((b - a).norm());
        }
        let nx = ((bounds.width() as f64) / h) as usize;
        let nz = ((bounds.depth() as f64) / h) as usize;
        let o = [f64::from(bounds.min[0]), f64::from(bounds.min[1])];
        let centre = |i: usize, j: usize| P::new(o[0] + (i as f64 + 0.5) * h, o[1] + (j as f64 + 0.5) * h);
        let free: Vec<bool> = (0..nx * nz).map(|c| point_free(centre(c % nx, c / nx))).collect();
        let near = |p: P| -> Vec<(usize, f64)> {
            let (ci, cj) = (((p[0] - o[0]) / h) as i64, ((p[1] - o[1]) / h) as i64);
            let mut out = Vec::new();
            for j in cj - 3..=cj + 3 {
                for i in ci - 3..=ci + 3 {
                    if i >= 0 && j >= 0 && (i as usize) < nx && (j as usize) < nz {
                        let c = j as usize * nx + i as usize;
                        let q = centre(i as usize, j as usize);
                        if free[c] && seg_free(p, q) {
                            out.push((c, (q - p).norm()));
                        }
                    }
                }
            }
            out
        };
        let to_b: std::collections::HashMap<usize, f64> = near(b).into_iter().collect();
        let mut dist = vec![f64::INFINITY; nx * nz];
        let mut heap = BinaryHeap::new();
        for (c, d) in near(a) {
            dist[c] = d;
            heap.push(MinItem { key: d, id: c as u32 });
        }
        let moves: [(i64, i64); 16] = [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
            (1, 2),
            (2, 1),
            (-1, 2),
            (-2, 1),
            (1, -2),
            (2, -1),
            (-1, -2),
            (-2, -1),
        ];
        let mut best = f64::INFINITY;
        while let Some(MinItem { key, id }) = heap.pop() {
            let c = id as usize;
            if key > dist[c] {
                continue;
            }
            if key >= best {
                break;
            }
            if let Some(e) = to_b.get(&c) {
                best = best.min(key + e);
            }
            let (i, j) = ((c % nx) as i64, (c / nx) as i64);
            for (di, dj) in moves {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni as usize >= nx || nj as usize >= nz {
                    continue;
                }
                let v = nj as usize * nx + ni as usize;
                let len = h * ((di * di + dj * dj) as f64).sqrt();
                if free[v]
                    && key + len < dist[v]
                    && seg_free(centre(i as usize, j as usize), centre(ni as usize, nj as usize))
                {
                    dist[v] = key + len;
                    heap.push(MinItem {
                        key: key + len,
                        id: v as u32,
                    });
                }
            }
        }
        best.is_finite().then_some(best)
    }

    /// Whether two boxes, or a box and the outer wall, leave a free gap narrower than 6 cm (which a
    /// 2 cm grid may not get through).
    fn narrow_passage(bounds: Rect, boxes: &[Rect], r: f32) -> bool {
        let narrow = |gap: f32| (2.0 * r - 1e-5..2.0 * r + 0.06).contains(&gap);
        boxes.iter().enumerate().any(|(i, p)| {
            boxes[i + 1..].iter().any(|q| {
                let dx = (q.min[0] - p.max[0]).max(p.min[0] - q.max[0]).max(0.0);
                let dz = (q.min[1] - p.max[1]).max(p.min[1] - q.max[1]).max(0.0);
                narrow((dx * dx + dz * dz).sqrt())
            }) || [
                p.min[0] - bounds.min[0],
                bounds.max[0] - p.max[0],
                p.min[1] - bounds.min[1],
                bounds.max[1] - p.max[1],
            ]
            .into_iter()
            .any(narrow)
        })
    }

    fn nearest_free(map: &GeodesicMap, p: [f32; 2]) -> Option<[f32; 2]> {
        (0..60).find_map(|ring: i32| {
            let mut found: Option<[f32; 2]> = None;
            for j in -ring..=ring {
                for i in -ring..=ring {
                    if i.abs().max(j.abs()) == ring {
                        let q = [p[0] + 0.05 * i as f32, p[1] + 0.05 * j as f32];
                        if map.clearance(q) >= 1e-4
                            && found.is_none_or(|f| (to64(q) - to64(p)).norm() < (to64(f) - to64(p)).norm())
                        {
                            found = Some(q);
                        }
                    }
                }
            }
            found
        })
    }

    fn layout() -> impl Strategy<Value = (Vec<Rect>, f32, [f32; 2], [f32; 2])> {
        let boxes = prop::collection::vec(
            (0.0f32..3.0, 0.0f32..2.5, 0.05f32..1.2, 0.05f32..1.2)
                .prop_map(|(x, z, w, d)| Rect::new(x - 0.5 * w, z - 0.5 * d, x + 0.5 * w, z + 0.5 * d)),
            0..=8,
        );
        let point = (0.0f32..3.0, 0.0f32..2.5).prop_map(|(x, z)| [x, z]);
        (boxes, 0.05f32..0.25, point.clone(), point)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn matches_a_fine_grid((boxes, r, a, b) in layout()) {
            let bounds = Rect::new(0.0, 0.0, 3.0, 2.5);
            let map = GeodesicMap::new(bounds, &boxes, r);
            if !map.is_free(a) || !map.is_free(b) {
                prop_assert_eq!(map.distance(a, b), None);
                prop_assert_eq!(map.distance(b, a), None);
            }
            // Move the ends to the nearest free points of a 5 cm lattice, so most cases compare.
            let (Some(a), Some(b)) = (nearest_free(&map, a), nearest_free(&map, b)) else {
                return Ok(());
            };
            let ours = map.distance(a, b);
            let reference = grid_reference(bounds, &boxes, f64::from(r), to64(a), to64(b), 0.02);
            if let Some(g) = reference {
                // Every grid path is a real free path: ours, the optimum, is never longer.
                let o = f64::from(ours.unwrap_or(f32::NAN));
                prop_assert!(o <= g + 1e-4, "ours {} > grid {}", o, g);
                // The grid overestimates by <= ~2.7% plus a few cells, unless it missed a passage
                // narrower than a few cells (then ours is shorter, and its path is checked below).
                if !narrow_passage(bounds, &boxes, r) {
                    prop_assert!(o >= g / 1.03 - 0.03, "ours {} << grid {}", o, g);
                }
            } else if ours.is_some() {
                prop_assert!(narrow_passage(bounds, &boxes, r), "only the grid finds no path");
            }
            if let Some(d) = ours {
                // A reachable answer the grid missed must come from a passage the grid is too
                // coarse for; the path check below still proves it is a real free path.
                let path = map.path(a, b).unwrap();
                check_path(&map, &path, a, b, d);
                let back = map.distance(b, a).unwrap_or(f32::NAN);
                prop_assert!((back - d).abs() <= 1e-4, "{} vs {}", d, back);
            } else {
                prop_assert!(map.distance(b, a).is_none());
            }
        }
    }
}
