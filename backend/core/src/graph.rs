//! The pixel-based topological map `G = (N, E)` of paper §III-B.
//!
//! Every matched pixel (after subsampling the correspondences) becomes a node. Correspondences are
//! zero-cost inter-frame edges; pixels of one frame are joined by intra-frame edges weighted by the
//! 3D distance of their points, with the connectivity chosen by [`IntraStrategy`]. With
//! [`BuildOptions::merge`] the nodes joined by zero-cost edges are merged into one (union-find), so a
//! 3D point seen in many frames costs one node; costs to the goal are identical either way.
//!
//! A node may therefore appear in several frames: each appearance is a *member* (frame, pixel,
//! 3D point in that frame's camera frame). Without merging every node has exactly one member.

use std::str::FromStr;

use crate::geometry::{ImageSize, Pixel, Point3, TeachRun, distance};
use crate::union_find::UnionFind;
use crate::{CoreError, delaunay, emst};
use rayon::prelude::*;

/// How the nodes of one frame are joined (paper Table II).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IntraStrategy {
    /// Exact Euclidean minimum spanning tree in 3D: the fewest edges that keep a frame connected.
    #[default]
    Emst,
    /// Edges of the 3D Delaunay tetrahedralisation (a superset of the EMST).
    Delaunay,
    /// The complete graph.
    Exhaustive,
}

impl IntraStrategy {
    pub const ALL: [IntraStrategy; 3] = [
        IntraStrategy::Emst,
        IntraStrategy::Delaunay,
        IntraStrategy::Exhaustive,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            IntraStrategy::Emst => "emst",
            IntraStrategy::Delaunay => "delaunay",
            IntraStrategy::Exhaustive => "exhaustive",
        }
    }

    fn code(&self) -> u8 {
        match self {
            IntraStrategy::Emst => 0,
            IntraStrategy::Delaunay => 1,
            IntraStrategy::Exhaustive => 2,
        }
    }

    pub(crate) fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.code() == code)
    }

    /// Undirected intra-frame edges over one frame's points (indices into `points`).
    pub fn edges(&self, points: &[Point3]) -> Vec<(u32, u32)> {
        match self {
            IntraStrategy::Emst => emst::euclidean_mst(points),
            IntraStrategy::Delaunay => delaunay::delaunay_edges(points),
            IntraStrategy::Exhaustive => {
                let n = points.len() as u32;
                (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect()
            }
        }
    }
}

impl std::fmt::Display for IntraStrategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for IntraStrategy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            format!("unknown intra-frame strategy {s:?} (expected emst, delaunay or exhaustive)")
        })
    }
}

/// Options of [`PixelMap::build`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BuildOptions {
    pub intra: IntraStrategy,
    /// Keep every `subsample`-th correspondence of each pair (rows 0, s, 2s, …), as the published
    /// code does with `[::10]`.
    pub subsample: usize,
    /// Merge nodes joined by zero-cost inter-frame edges.
    pub merge: bool,
    /// Drop correspondences whose pixels have a confidence below this (when confidences exist).
    pub min_confidence: Option<f32>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            intra: IntraStrategy::Emst,
            subsample: 10,
            merge: false,
            min_confidence: None,
        }
    }
}

/// A kept correspondence: frame A, its pixel index, frame B, its pixel index.
type Correspondence = (u32, u32, u32, u32);

/// One direction of an edge in a CSR row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arc {
    pub target: u32,
    pub weight: f32,
}

/// An undirected weighted graph in compressed sparse rows, each edge stored in both directions,
/// rows sorted by target.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CsrGraph {
    pub(crate) offsets: Vec<u32>,
    pub(crate) arcs: Vec<Arc>,
}

impl CsrGraph {
    /// Builds from undirected edges `(a, b, w)`; parallel edges keep the lightest, self-loops are
    /// dropped. Counting sort into rows, then each (short) row is sorted on its own.
    pub fn from_edges(node_count: usize, edges: &mut Vec<(u32, u32, f32)>) -> Self {
        edges.retain(|e| e.0 != e.1);
        let mut offsets = vec![0u32; node_count + 1];
        for &(a, b, _) in edges.iter() {
            offsets[a as usize + 1] += 1;
            offsets[b as usize + 1] += 1;
        }
        for i in 0..node_count {
            offsets[i + 1] += offsets[i];
        }
        let mut cursor: Vec<u32> = offsets[..node_count].to_vec();
        let mut arcs = vec![
            Arc {
                target: 0,
                weight: 0.0
            };
            edges.len() * 2
        ];
        for &(a, b, weight) in edges.iter() {
            for (from, target) in [(a, b), (b, a)] {
                arcs[cursor[from as usize] as usize] = Arc { target, weight };
                cursor[from as usize] += 1;
            }
        }
        // Sort each row and drop parallel arcs in place, compacting the rows towards the front.
        let mut write = 0usize;
        let mut row_start = 0usize;
        for v in 0..node_count {
            let row_end = offsets[v + 1] as usize;
            let row = &mut arcs[row_start..row_end];
            row.sort_unstable_by(|x, y| x.target.cmp(&y.target).then(x.weight.total_cmp(&y.weight)));
            offsets[v] = write as u32;
            let mut previous = u32::MAX;
            for i in row_start..row_end {
                let arc = arcs[i];
                if arc.target != previous {
                    arcs[write] = arc;
                    write += 1;
                    previous = arc.target;
                }
            }
            row_start = row_end;
        }
        offsets[node_count] = write as u32;
        arcs.truncate(write);
        Self { offsets, arcs }
    }

    pub fn node_count(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Number of undirected edges.
    pub fn edge_count(&self) -> usize {
        self.arcs.len() / 2
    }

    /// The arcs leaving `node`.
    #[inline]
    pub fn row(&self, node: u32) -> &[Arc] {
        &self.arcs[self.offsets[node as usize] as usize..self.offsets[node as usize + 1] as usize]
    }

    /// Neighbours of `node` with edge weights.
    pub fn neighbours(&self, node: u32) -> impl Iterator<Item = (u32, f32)> + '_ {
        self.row(node).iter().map(|a| (a.target, a.weight))
    }

    /// Every undirected edge once, as `(a, b, w)` with `a < b`, ascending.
    pub fn undirected_edges(&self) -> impl Iterator<Item = (u32, u32, f32)> + '_ {
        (0..self.node_count() as u32).flat_map(move |a| {
            self.neighbours(a)
                .filter(move |&(b, _)| a < b)
                .map(move |(b, w)| (a, b, w))
        })
    }
}

/// Counts of what a build produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BuildStats {
    /// Correspondences kept after subsampling and validity checks.
    pub correspondences: usize,
    /// Subsampled correspondences dropped because a pixel had no valid 3D point (or low confidence).
    pub dropped_invalid: usize,
    /// Distinct (frame, pixel) members before merging.
    pub members: usize,
    pub inter_edges: usize,
    pub intra_edges: usize,
}

/// The pixel-relative map: graph, and where each node appears in the teach frames.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelMap {
    pub(crate) image_size: ImageSize,
    pub(crate) options: BuildOptions,
    /// `frame_offsets[f]..frame_offsets[f + 1]` are the members of frame `f`, by ascending pixel.
    pub(crate) frame_offsets: Vec<u32>,
    pub(crate) member_pixel: Vec<u32>,
    pub(crate) member_point: Vec<Point3>,
    pub(crate) member_node: Vec<u32>,
    pub(crate) graph: CsrGraph,
    pub(crate) stats: BuildStats,
}

/// Time spent in each stage of a build, in seconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BuildTimings {
    pub nodes: f64,
    pub intra: f64,
    pub merge: f64,
    pub csr: f64,
}

impl PixelMap {
    /// Builds the map from a teach run.
    pub fn build(run: &TeachRun, options: &BuildOptions) -> Result<PixelMap, CoreError> {
        Self::build_timed(run, options).map(|(map, _)| map)
    }

    /// Builds the map and reports how long each stage took.
    pub fn build_timed(
        run: &TeachRun,
        options: &BuildOptions,
    ) -> Result<(PixelMap, BuildTimings), CoreError> {
        run.validate()?;
        if options.subsample == 0 {
            return Err(CoreError::ZeroSubsample);
        }
        let size = run.image_size().ok_or(CoreError::NoFrames)?;
        let frames = run.frame_count();
        let mut timings = BuildTimings::default();
        let clock = std::time::Instant::now();

        // 1. Subsampled, valid correspondences as (frame, pixel index) pairs.
        let usable = |frame: u32, p: Pixel| -> bool {
            let idx = size.index(p);
            if run.pointmaps[frame as usize].valid_at(idx).is_none() {
                return false;
            }
            match (options.min_confidence, run.confidences.get(frame as usize)) {
                (Some(min), Some(conf)) => conf[idx as usize] >= min,
                _ => true,
            }
        };
        let mut pairs: Vec<&crate::geometry::PairMatches> = run.pairs.iter().collect();
        pairs.sort_by_key(|p| (p.frame_a.min(p.frame_b), p.frame_a.max(p.frame_b)));
        let mut stats = BuildStats::default();
        // The validity look-ups read scattered pixels of every pointmap (cache misses, most of this
        // stage): pairs are checked in parallel, then gathered in pair order.
        let kept: Vec<(Vec<Correspondence>, usize)> = pairs
            .par_iter()
            .map(|pair| {
                let mut kept = Vec::new();
                let mut dropped = 0;
                for &(pa, pb) in pair.matches.iter().step_by(options.subsample) {
                    if usable(pair.frame_a, pa) && usable(pair.frame_b, pb) {
                        kept.push((pair.frame_a, size.index(pa), pair.frame_b, size.index(pb)));
                    } else {
                        dropped += 1;
                    }
                }
                (kept, dropped)
            })
            .collect();
        let mut correspondences: Vec<Correspondence> =
            Vec::with_capacity(kept.iter().map(|k| k.0.len()).sum());
        let mut frame_pixels: Vec<Vec<u32>> = vec![Vec::new(); frames];
        for (pair_kept, dropped) in kept {
            stats.dropped_invalid += dropped;
            for &(fa, ia, fb, ib) in &pair_kept {
                frame_pixels[fa as usize].push(ia);
                frame_pixels[fb as usize].push(ib);
            }
            correspondences.extend(pair_kept);
        }
        stats.correspondences = correspondences.len();

        // 2. Members: distinct pixels per frame, ascending; member id = node id before merging.
        let mut frame_offsets = Vec::with_capacity(frames + 1);
        frame_offsets.push(0u32);
        let mut member_pixel = Vec::new();
        frame_pixels.par_iter_mut().for_each(|pixels| {
            pixels.sort_unstable();
            pixels.dedup();
        });
        for pixels in &frame_pixels {
            member_pixel.extend_from_slice(pixels);
            frame_offsets.push(checked_u32(member_pixel.len(), "members")?);
        }
        drop(frame_pixels);
        let member_point: Vec<Point3> = (0..frames)
            .into_par_iter()
            .flat_map_iter(|f| {
                let points = run.pointmaps[f].points();
                let range = frame_offsets[f] as usize..frame_offsets[f + 1] as usize;
                member_pixel[range].iter().map(move |&px| points[px as usize])
            })
            .collect();
        let member_of = |frame: u32, pixel: u32| -> u32 {
            let s = frame_offsets[frame as usize] as usize;
            let e = frame_offsets[frame as usize + 1] as usize;
            // Present by construction: every correspondence pixel was inserted above.
            let local = member_pixel[s..e].binary_search(&pixel).unwrap_or_else(|i| i);
            (s + local) as u32
        };
        let mut inter: Vec<(u32, u32, f32)> = correspondences
            .par_iter()
            .map(|&(fa, ia, fb, ib)| (member_of(fa, ia), member_of(fb, ib), 0.0))
            .collect();
        drop(correspondences);
        stats.members = member_pixel.len();
        timings.nodes = clock.elapsed().as_secs_f64();

        // 3. Intra-frame edges, weighted by 3D distance within the frame.
        let clock = std::time::Instant::now();
        // Frames are independent: built in parallel, concatenated in frame order (deterministic).
        let per_frame: Vec<Vec<(u32, u32, f32)>> = (0..frames)
            .into_par_iter()
            .map(|f| {
                let (s, e) = (frame_offsets[f] as usize, frame_offsets[f + 1] as usize);
                let points = &member_point[s..e];
                options
                    .intra
                    .edges(points)
                    .into_iter()
                    .map(|(i, j)| {
                        (
                            s as u32 + i,
                            s as u32 + j,
                            distance(&points[i as usize], &points[j as usize]),
                        )
                    })
                    .collect()
            })
            .collect();
        let mut edges: Vec<(u32, u32, f32)> = Vec::with_capacity(per_frame.iter().map(Vec::len).sum());
        for frame_edges in per_frame {
            edges.extend(frame_edges);
        }
        timings.intra = clock.elapsed().as_secs_f64();

        // 4. Optional merge of zero-cost components, then CSR.
        let clock = std::time::Instant::now();
        let member_count = member_pixel.len();
        let (member_node, node_count) = if options.merge {
            let mut uf = UnionFind::new(member_count);
            for &(a, b, _) in &inter {
                uf.union(a, b);
            }
            inter.clear();
            // Merged ids follow the smallest member of each set, so the numbering is deterministic.
            let mut node_of_root = vec![u32::MAX; member_count];
            let mut member_node = Vec::with_capacity(member_count);
            let mut next = 0u32;
            for m in 0..member_count as u32 {
                let root = uf.find(m) as usize;
                if node_of_root[root] == u32::MAX {
                    node_of_root[root] = next;
                    next += 1;
                }
                member_node.push(node_of_root[root]);
            }
            for e in edges.iter_mut() {
                e.0 = member_node[e.0 as usize];
                e.1 = member_node[e.1 as usize];
            }
            edges.retain(|e| e.0 != e.1);
            (member_node, next as usize)
        } else {
            (Vec::new(), member_count)
        };
        timings.merge = clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        edges.append(&mut inter);
        let graph = CsrGraph::from_edges(node_count, &mut edges);
        timings.csr = clock.elapsed().as_secs_f64();
        let mut map = PixelMap {
            image_size: size,
            options: *options,
            frame_offsets,
            member_pixel,
            member_point,
            member_node,
            graph,
            stats,
        };
        // Counted on the final graph: parallel and merged edges are gone by now.
        map.stats.inter_edges = map.count_inter_edges();
        map.stats.intra_edges = map.graph.edge_count() - map.stats.inter_edges;
        Ok((map, timings))
    }

    /// Zero-weight edges joining members of different frames (none after merging).
    fn count_inter_edges(&self) -> usize {
        if self.is_merged() {
            return 0;
        }
        let frame_of = self.member_frames();
        self.graph
            .undirected_edges()
            .filter(|&(a, b, _)| frame_of[a as usize] != frame_of[b as usize])
            .count()
    }

    fn member_frames(&self) -> Vec<u32> {
        let mut out = Vec::with_capacity(self.member_pixel.len());
        for f in 0..self.frame_count() {
            out.extend(std::iter::repeat_n(f as u32, self.frame_members(f as u32).len()));
        }
        out
    }

    pub fn image_size(&self) -> ImageSize {
        self.image_size
    }

    pub fn options(&self) -> &BuildOptions {
        &self.options
    }

    pub fn stats(&self) -> &BuildStats {
        &self.stats
    }

    pub fn graph(&self) -> &CsrGraph {
        &self.graph
    }

    pub fn frame_count(&self) -> usize {
        self.frame_offsets.len() - 1
    }

    pub fn node_count(&self) -> usize {
        self.graph.node_count()
    }

    pub fn edge_count(&self) -> usize {
        self.graph.edge_count()
    }

    pub fn is_merged(&self) -> bool {
        self.options.merge
    }

    /// The members of one frame (an empty range for an unknown frame).
    pub fn frame_members(&self, frame: u32) -> std::ops::Range<usize> {
        match (
            self.frame_offsets.get(frame as usize),
            self.frame_offsets.get(frame as usize + 1),
        ) {
            (Some(&s), Some(&e)) => s as usize..e as usize,
            _ => 0..0,
        }
    }

    /// Pixel indices (row-major) of one frame's members, ascending.
    pub fn frame_pixels(&self, frame: u32) -> &[u32] {
        &self.member_pixel[self.frame_members(frame)]
    }

    /// 3D points (in that frame's camera frame) of one frame's members.
    pub fn frame_points(&self, frame: u32) -> &[Point3] {
        &self.member_point[self.frame_members(frame)]
    }

    /// Graph node of a member.
    #[inline]
    pub fn member_node(&self, member: usize) -> u32 {
        if self.member_node.is_empty() {
            member as u32
        } else {
            self.member_node[member]
        }
    }

    /// Total members (frame appearances of nodes).
    pub fn member_count(&self) -> usize {
        self.member_pixel.len()
    }
}

pub(crate) fn checked_u32(n: usize, what: &'static str) -> Result<u32, CoreError> {
    u32::try_from(n).map_err(|_| CoreError::TooLarge { what, count: n })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneSpec, synthetic_teach_run};
    use proptest::prelude::*;

    fn member_costs(map: &PixelMap, costs: &crate::NodeCosts) -> Vec<(u32, u32, f32)> {
        (0..map.frame_count() as u32)
            .flat_map(|f| {
                let members = map.frame_members(f);
                members.map(move |m| (f, map.member_pixel[m], costs.get(map.member_node(m))))
            })
            .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]
        #[test]
        fn merging_keeps_every_cost(seed in 0u64..1000, frames in 3usize..9, subsample in 1usize..12, strategy in 0usize..3) {
            let mut spec = SceneSpec::small(frames);
            spec.seed = seed;
            let scene = synthetic_teach_run(&spec);
            let intra = IntraStrategy::ALL[strategy];
            let plain = BuildOptions { intra, subsample, merge: false, min_confidence: None };
            let merged = BuildOptions { merge: true, ..plain };
            let a = PixelMap::build(&scene.run, &plain).unwrap();
            let b = PixelMap::build(&scene.run, &merged).unwrap();
            prop_assert!(b.node_count() <= a.node_count());
            prop_assert_eq!(a.member_count(), b.member_count());
            let pm = &scene.run.pointmaps[scene.goal.frame as usize];
            let ca = a.plan(&scene.goal, Some(pm)).unwrap();
            let cb = b.plan(&scene.goal, Some(pm)).unwrap();
            prop_assert_eq!(member_costs(&a, &ca), member_costs(&b, &cb));
        }
    }

    #[test]
    fn nodes_edges_and_strategies() {
        let scene = synthetic_teach_run(&SceneSpec::small(8));
        let opts = |intra| BuildOptions {
            intra,
            ..BuildOptions::default()
        };
        let emst = PixelMap::build(&scene.run, &opts(IntraStrategy::Emst)).unwrap();
        let full = PixelMap::build(&scene.run, &opts(IntraStrategy::Exhaustive)).unwrap();
        let delaunay = PixelMap::build(&scene.run, &opts(IntraStrategy::Delaunay)).unwrap();
        assert_eq!(emst.node_count(), full.node_count());
        assert_eq!(emst.node_count(), delaunay.node_count());
        let mut tree_edges = 0;
        let mut complete_edges = 0;
        for f in 0..8 {
            let k = emst.frame_members(f).len();
            tree_edges += k.saturating_sub(1);
            complete_edges += k * k.saturating_sub(1) / 2;
        }
        assert_eq!(emst.stats().intra_edges, tree_edges);
        assert_eq!(full.stats().intra_edges, complete_edges);
        assert!(delaunay.stats().intra_edges >= tree_edges && delaunay.stats().intra_edges <= complete_edges);
        assert_eq!(emst.stats().inter_edges, full.stats().inter_edges);
        assert!(emst.stats().inter_edges > 0);
        // Every pixel that took part in a kept correspondence is a node with a valid point.
        for f in 0..8u32 {
            for (px, p) in emst.frame_pixels(f).iter().zip(emst.frame_points(f)) {
                assert_eq!(scene.run.pointmaps[f as usize].valid_at(*px), Some(*p));
            }
        }
        // Deterministic.
        assert_eq!(
            emst,
            PixelMap::build(&scene.run, &opts(IntraStrategy::Emst)).unwrap()
        );
    }

    #[test]
    fn subsampling_keeps_every_nth_row_and_drops_invalid_points() {
        let mut scene = synthetic_teach_run(&SceneSpec::small(4));
        let all = BuildOptions {
            subsample: 1,
            ..BuildOptions::default()
        };
        let tenth = BuildOptions::default();
        let dense = PixelMap::build(&scene.run, &all).unwrap();
        let sparse = PixelMap::build(&scene.run, &tenth).unwrap();
        let rows: usize = scene.run.pairs.iter().map(|p| p.matches.len()).sum();
        let tenth_rows: usize = scene.run.pairs.iter().map(|p| p.matches.len().div_ceil(10)).sum();
        assert_eq!(dense.stats().correspondences, rows);
        assert_eq!(sparse.stats().correspondences, tenth_rows);
        assert!(sparse.node_count() < dense.node_count());
        // Invalidate the first matched pixel of frame 0: its correspondences are dropped.
        let (pa, _) = scene.run.pairs[0].matches[0];
        let idx = (pa.y * 64 + pa.x) as usize;
        scene.run.pointmaps[0].points_mut()[idx] = [f32::NAN; 3];
        let damaged = PixelMap::build(&scene.run, &all).unwrap();
        assert!(damaged.stats().dropped_invalid >= 1);
        assert!(!damaged.frame_pixels(0).contains(&(idx as u32)));
    }

    #[test]
    fn bad_runs_are_refused() {
        let scene = synthetic_teach_run(&SceneSpec::small(3));
        let mut run = scene.run.clone();
        run.pairs[0]
            .matches
            .push((crate::Pixel::new(64, 0), crate::Pixel::new(0, 0)));
        assert!(matches!(
            PixelMap::build(&run, &BuildOptions::default()),
            Err(CoreError::MatchOutOfImage { .. })
        ));
        let mut run = scene.run.clone();
        run.pairs[0].frame_b = 7;
        assert!(matches!(
            PixelMap::build(&run, &BuildOptions::default()),
            Err(CoreError::PairFrames { .. })
        ));
        let zero = BuildOptions {
            subsample: 0,
            ..BuildOptions::default()
        };
        assert!(matches!(
            PixelMap::build(&scene.run, &zero),
            Err(CoreError::ZeroSubsample)
        ));
        assert!(matches!(
            PixelMap::build(&TeachRun::default(), &BuildOptions::default()),
            Err(CoreError::NoFrames)
        ));
    }
}
