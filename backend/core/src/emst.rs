//! Exact Euclidean minimum spanning trees in 3D.
//!
//! Small sets use Prim's algorithm on the implicit complete graph (O(n²), branch-free inner loop);
//! larger sets use Borůvka rounds in which every point finds its nearest point of another component
//! through a k-d tree whose nodes remember when all their points already share one component.
//! Both order edges by (squared distance, smaller index, larger index), so ties are broken the same
//! way and the result is a minimum spanning tree of the complete Euclidean graph.

use crate::geometry::{Aabb, Point3, distance_squared};
use crate::union_find::UnionFind;

/// Below this many points Prim's dense loop beats building a tree (measured: 1,000 points take
/// about the same time either way on one core).
const PRIM_MAX_POINTS: usize = 1000;
const LEAF_SIZE: usize = 8;

/// Edges `(i, j)` with `i < j` of a Euclidean minimum spanning tree of `points` (n − 1 edges for
/// n ≥ 1 points, in no particular order). Points must be finite.
pub fn euclidean_mst(points: &[Point3]) -> Vec<(u32, u32)> {
    if points.len() <= PRIM_MAX_POINTS {
        prim_dense(points)
    } else {
        boruvka_kd_tree(points)
    }
}

/// Prim's algorithm over structure-of-arrays with the tree's points swapped out of the working set,
/// so its one inner loop (relax, and the running minimum) runs over dense `f32` lanes; compiled for
/// the widest instruction set the CPU has (the same operations in the same order on every path, so
/// the same tree).
fn prim_dense(points: &[Point3]) -> Vec<(u32, u32)> {
    crate::simd::SimdPath::current().dispatch(PrimDense { points })
}

struct PrimDense<'p> {
    points: &'p [Point3],
}

impl pulp::WithSimd for PrimDense<'_> {
    type Output = Vec<(u32, u32)>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> Self::Output {
        prim_dense_loop(simd, self.points)
    }
}

#[inline(always)]
fn prim_dense_loop<S: pulp::Simd>(simd: S, points: &[Point3]) -> Vec<(u32, u32)> {
    let n = points.len();
    if n < 2 {
        return Vec::new();
    }
    let lanes = S::F32_LANES;
    // Working set `0..len` of the points not yet in the tree, padded to whole vectors; a padding
    // slot has NaN coordinates (so it never relaxes) and an infinite best (so it is never least).
    // Ids and parents are below 2²⁴ (`PRIM_MAX_POINTS`), so `f32` holds them exactly.
    let padded = (n - 1).next_multiple_of(lanes);
    let column = |k: usize| {
        let mut v: Vec<f32> = points[1..].iter().map(|p| p[k]).collect();
        v.resize(padded, f32::NAN);
        v
    };
    let (mut xs, mut ys, mut zs) = (column(0), column(1), column(2));
    let mut ids: Vec<f32> = (1..n).map(|i| i as f32).collect();
    ids.resize(padded, 0.0);
    let mut best = vec![f32::INFINITY; padded];
    let mut parent = vec![0f32; padded];
    let mut edges = Vec::with_capacity(n - 1);
    let (mut cx, mut cy, mut cz, mut current) = (points[0][0], points[0][1], points[0][2], 0f32);
    let iota = crate::simd::lane_numbers(simd);
    let step = simd.splat_f32s(lanes as f32);
    let inf = simd.splat_f32s(f32::INFINITY);
    for len in (1..n).rev() {
        // Relax every point against the newest tree point and keep, per lane, the least best and
        // the first position holding it.
        let vectors = len.div_ceil(lanes);
        let (x, _) = S::as_simd_f32s(&xs[..vectors * lanes]);
        let (y, _) = S::as_simd_f32s(&ys[..vectors * lanes]);
        let (z, _) = S::as_simd_f32s(&zs[..vectors * lanes]);
        let (b, _) = S::as_mut_simd_f32s(&mut best[..vectors * lanes]);
        let (par, _) = S::as_mut_simd_f32s(&mut parent[..vectors * lanes]);
        let (px, py, pz, pc) = (
            simd.splat_f32s(cx),
            simd.splat_f32s(cy),
            simd.splat_f32s(cz),
            simd.splat_f32s(current),
        );
        let (mut lane_best, mut lane_at, mut at) = (inf, inf, iota);
        for v in 0..vectors {
            let (dx, dy, dz) = (
                simd.sub_f32s(x[v], px),
                simd.sub_f32s(y[v], py),
                simd.sub_f32s(z[v], pz),
            );
            // Separate products and sums, no fused multiply-add: the same bits on every path.
            let d = simd.add_f32s(
                simd.add_f32s(simd.mul_f32s(dx, dx), simd.mul_f32s(dy, dy)),
                simd.mul_f32s(dz, dz),
            );
            let closer = simd.less_than_f32s(d, b[v]);
            b[v] = simd.select_f32s(closer, d, b[v]);
            par[v] = simd.select_f32s(closer, pc, par[v]);
            let lower = simd.less_than_f32s(b[v], lane_best);
            lane_best = simd.select_f32s(lower, b[v], lane_best);
            lane_at = simd.select_f32s(lower, at, lane_at);
            at = simd.add_f32s(at, step);
        }
        // The first position of the least value, as a scan from the front finds it.
        let minimum = simd.reduce_min_f32s(lane_best);
        let first = simd.select_f32s(simd.equal_f32s(lane_best, simd.splat_f32s(minimum)), lane_at, inf);
        let k = simd.reduce_min_f32s(first);
        // Infinite only when every distance is infinite or NaN (points must be finite).
        let k = if k.is_finite() { k as usize } else { 0 };
        let (a, b) = (parent[k] as u32, ids[k] as u32);
        edges.push((a.min(b), a.max(b)));
        (cx, cy, cz, current) = (xs[k], ys[k], zs[k], ids[k]);
        // Remove `k`: the last point of the working set takes its place, its slot becomes padding.
        let last = len - 1;
        for column in [&mut xs, &mut ys, &mut zs] {
            column[k] = column[last];
            column[last] = f32::NAN;
        }
        (ids[k], best[k], parent[k]) = (ids[last], best[last], parent[last]);
        best[last] = f32::INFINITY;
    }
    edges
}

/// Prim's algorithm on the complete graph with lexicographic tie-breaking: the reference the fast path is tested against, and the
/// fast path itself for small sets.
pub fn prim_complete_graph(points: &[Point3]) -> Vec<(u32, u32)> {
    let n = points.len();
    if n < 2 {
        return Vec::new();
    }
    let mut in_tree = vec![false; n];
    let mut best = vec![f32::INFINITY; n];
    let mut parent = vec![0u32; n];
    let mut edges = Vec::with_capacity(n - 1);
    let mut current = 0usize;
    in_tree[0] = true;
    for _ in 1..n {
        let p = points[current];
        let mut next = usize::MAX;
        let mut next_key = (f32::INFINITY, u32::MAX, u32::MAX);
        for j in 0..n {
            if in_tree[j] {
                continue;
            }
            let d = distance_squared(&p, &points[j]);
            let candidate = edge_key(d, current as u32, j as u32);
            if candidate < edge_key(best[j], parent[j], j as u32) {
                best[j] = d;
                parent[j] = current as u32;
            }
            let key = edge_key(best[j], parent[j], j as u32);
            if key < next_key {
                next_key = key;
                next = j;
            }
        }
        in_tree[next] = true;
        let a = parent[next];
        let b = next as u32;
        edges.push((a.min(b), a.max(b)));
        current = next;
    }
    edges
}

#[inline]
fn edge_key(d2: f32, a: u32, b: u32) -> (f32, u32, u32) {
    (d2, a.min(b), a.max(b))
}

#[inline]
fn key_less(a: (f32, u32, u32), b: (f32, u32, u32)) -> bool {
    a.0 < b.0 || (a.0 == b.0 && (a.1, a.2) < (b.1, b.2))
}

#[derive(Debug, Clone, Copy)]
struct KdNode {
    bbox: Aabb,
    start: u32,
    end: u32,
    /// Index of the first child; the second child follows its subtree. 0 for leaves.
    left: u32,
    right: u32,
}

/// A k-d tree over point indices, leaves of at most `LEAF_SIZE` points.
#[derive(Debug)]
struct KdTree {
    nodes: Vec<KdNode>,
    order: Vec<u32>,
}

impl KdTree {
    fn build(points: &[Point3]) -> Self {
        let mut tree = KdTree {
            nodes: Vec::new(),
            order: (0..points.len() as u32).collect(),
        };
        tree.build_node(points, 0, points.len());
        tree
    }

    fn build_node(&mut self, points: &[Point3], start: usize, end: usize) -> u32 {
        let mut bbox = Aabb::EMPTY;
        for &i in &self.order[start..end] {
            bbox.grow(&points[i as usize]);
        }
        let id = self.nodes.len() as u32;
        self.nodes.push(KdNode {
            bbox,
            start: start as u32,
            end: end as u32,
            left: 0,
            right: 0,
        });
        if end - start > LEAF_SIZE {
            let extent = [
                bbox.max[0] - bbox.min[0],
                bbox.max[1] - bbox.min[1],
                bbox.max[2] - bbox.min[2],
            ];
            let axis = if extent[0] >= extent[1] && extent[0] >= extent[2] {
                0
            } else if extent[1] >= extent[2] {
                1
            } else {
                2
            };
            let mid = (start + end) / 2;
            self.order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
                points[a as usize][axis].total_cmp(&points[b as usize][axis])
            });
            let left = self.build_node(points, start, mid);
            let right = self.build_node(points, mid, end);
            self.nodes[id as usize].left = left;
            self.nodes[id as usize].right = right;
        }
        id
    }
}

const MIXED: u32 = u32::MAX;

fn boruvka_kd_tree(points: &[Point3]) -> Vec<(u32, u32)> {
    let n = points.len();
    let tree = KdTree::build(points);
    let mut uf = UnionFind::new(n);
    let mut edges = Vec::with_capacity(n.saturating_sub(1));
    let mut component = vec![0u32; n];
    let mut node_component = vec![MIXED; tree.nodes.len()];
    let mut best: Vec<(f32, u32, u32)> = vec![(f32::INFINITY, u32::MAX, u32::MAX); n];
    let mut stack: Vec<u32> = Vec::with_capacity(64);
    while edges.len() + 1 < n {
        for (i, c) in component.iter_mut().enumerate() {
            *c = uf.find(i as u32);
        }
        // Children come after their parent, so a reverse sweep sees children first.
        for id in (0..tree.nodes.len()).rev() {
            let node = tree.nodes[id];
            node_component[id] = if node.left == 0 {
                let members = &tree.order[node.start as usize..node.end as usize];
                let first = component[members[0] as usize];
                if members.iter().all(|&m| component[m as usize] == first) {
                    first
                } else {
                    MIXED
                }
            } else {
                let l = node_component[node.left as usize];
                if l == node_component[node.right as usize] {
                    l
                } else {
                    MIXED
                }
            };
        }
        for &q in &tree.order {
            let c = component[q as usize];
            let query = points[q as usize];
            let mut found = best[c as usize];
            stack.clear();
            stack.push(0);
            while let Some(id) = stack.pop() {
                let node = &tree.nodes[id as usize];
                if node_component[id as usize] == c || node.bbox.min_distance_squared(&query) > found.0 {
                    continue;
                }
                if node.left == 0 {
                    for &p in &tree.order[node.start as usize..node.end as usize] {
                        if component[p as usize] == c {
                            continue;
                        }
                        let key = edge_key(distance_squared(&query, &points[p as usize]), q, p);
                        if key_less(key, found) {
                            found = key;
                        }
                    }
                } else {
                    let (l, r) = (node.left, node.right);
                    let dl = tree.nodes[l as usize].bbox.min_distance_squared(&query);
                    let dr = tree.nodes[r as usize].bbox.min_distance_squared(&query);
                    // Visit the nearer child first: push it last.
                    if dl <= dr {
                        stack.push(r);
                        stack.push(l);
                    } else {
                        stack.push(l);
                        stack.push(r);
                    }
                }
            }
            best[c as usize] = found;
        }
        let mut progressed = false;
        for c in 0..n {
            let (d2, a, b) = best[c];
            if d2.is_finite() && uf.union(a, b) {
                edges.push((a, b));
                progressed = true;
            }
            best[c] = (f32::INFINITY, u32::MAX, u32::MAX);
        }
        if !progressed {
            break; // only reachable with non-finite input
        }
    }
    edges
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::distance;
    use proptest::prelude::*;

    fn weights_sorted(points: &[Point3], edges: &[(u32, u32)]) -> Vec<f32> {
        let mut w: Vec<f32> = edges
            .iter()
            .map(|&(a, b)| distance(&points[a as usize], &points[b as usize]))
            .collect();
        w.sort_by(f32::total_cmp);
        w
    }

    fn is_spanning_tree(n: usize, edges: &[(u32, u32)]) -> bool {
        let mut uf = UnionFind::new(n);
        edges.len() + 1 == n.max(1) && edges.iter().all(|&(a, b)| a < b && uf.union(a, b))
    }

    fn cloud() -> impl Strategy<Value = Vec<Point3>> {
        prop::collection::vec(
            (-5.0f32..5.0, -5.0f32..5.0, 0.1f32..10.0).prop_map(|(x, y, z)| [x, y, z]),
            0..600,
        )
    }

    /// Points on a coarse lattice: many exactly equal distances and duplicate points.
    fn lattice_cloud() -> impl Strategy<Value = Vec<Point3>> {
        prop::collection::vec(
            (0u8..6, 0u8..6, 0u8..3).prop_map(|(x, y, z)| [x as f32, y as f32, z as f32]),
            0..400,
        )
    }

    /// Prim's dense loop as a plain scan (relax, then the first position of the least best), the
    /// order of choices every SIMD path must reproduce.
    fn prim_dense_scan(points: &[Point3]) -> Vec<(u32, u32)> {
        let n = points.len();
        if n < 2 {
            return Vec::new();
        }
        let mut rest: Vec<(Point3, u32, f32, u32)> =
            (1..n).map(|i| (points[i], i as u32, f32::INFINITY, 0)).collect();
        let mut edges = Vec::new();
        let mut current = (points[0], 0u32);
        while !rest.is_empty() {
            for (p, _, best, parent) in rest.iter_mut() {
                let (dx, dy, dz) = (p[0] - current.0[0], p[1] - current.0[1], p[2] - current.0[2]);
                let d = dx * dx + dy * dy + dz * dz;
                if d < *best {
                    (*best, *parent) = (d, current.1);
                }
            }
            let minimum = rest.iter().map(|r| r.2).fold(f32::INFINITY, f32::min);
            let k = rest.iter().position(|r| r.2 == minimum).unwrap_or(0);
            let (p, id, _, parent) = rest.swap_remove(k);
            edges.push((parent.min(id), parent.max(id)));
            current = (p, id);
        }
        edges
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// The same tree, edge for edge in the same order, on every instruction set: maps built on
        /// different CPUs are identical.
        #[test]
        fn dense_prim_is_the_same_scan_on_every_simd_path(points in cloud(), lattice in lattice_cloud()) {
            for points in [&points, &lattice] {
                let scan = prim_dense_scan(points);
                for path in crate::simd::SimdPath::available() {
                    prop_assert_eq!(&path.dispatch(PrimDense { points }), &scan, "{:?}", path);
                }
            }
        }

        #[test]
        fn boruvka_weight_equals_prim(points in cloud()) {
            let fast = boruvka_kd_tree(&points);
            let reference = prim_complete_graph(&points);
            prop_assert!(is_spanning_tree(points.len(), &fast));
            prop_assert!(is_spanning_tree(points.len(), &reference));
            // All minimum spanning trees share the same multiset of weights ...
            prop_assert_eq!(weights_sorted(&points, &fast), weights_sorted(&points, &reference));
            // ... and with the same total order on edges the tree itself is unique.
            let (mut f, mut r) = (fast.clone(), reference.clone());
            f.sort_unstable();
            r.sort_unstable();
            prop_assert_eq!(f, r);
        }

        #[test]
        fn dense_prim_weight_equals_reference(points in cloud()) {
            let fast = prim_dense(&points);
            prop_assert!(is_spanning_tree(points.len(), &fast));
            prop_assert_eq!(weights_sorted(&points, &fast), weights_sorted(&points, &prim_complete_graph(&points)));
        }

        #[test]
        fn ties_and_duplicates_still_give_a_minimum_tree(points in lattice_cloud()) {
            let fast = prim_dense(&points);
            let fast_tree = boruvka_kd_tree(&points);
            let reference = prim_complete_graph(&points);
            prop_assert!(is_spanning_tree(points.len(), &fast));
            prop_assert_eq!(weights_sorted(&points, &fast), weights_sorted(&points, &reference));
            prop_assert_eq!(weights_sorted(&points, &fast_tree), weights_sorted(&points, &reference));
        }
    }

    #[test]
    fn tiny_inputs() {
        assert!(euclidean_mst(&[]).is_empty());
        assert!(euclidean_mst(&[[0.0, 0.0, 1.0]]).is_empty());
        assert_eq!(euclidean_mst(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]), vec![(0, 1)]);
    }

    #[test]
    fn chain_is_recovered() {
        let points: Vec<Point3> = (0..1000).map(|i| [i as f32 * 0.01, 0.0, 1.0]).collect();
        let mut edges = euclidean_mst(&points);
        edges.sort_unstable();
        let expected: Vec<(u32, u32)> = (0..999).map(|i| (i, i + 1)).collect();
        assert_eq!(edges, expected);
    }
}
