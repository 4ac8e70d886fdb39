//! Cost to the goal for every node (paper §III-C, "Topological Path to the Goal").
//!
//! The goal region's nodes are the sources of a multi-source Dijkstra. When the region holds no node,
//! its 3D centroid is joined to every node of its frame by 3D distance, as the published code does.

use std::collections::HashSet;

use crate::geometry::{Point3, Pointmap, distance};
use crate::graph::{CsrGraph, PixelMap};
use crate::{CoreError, Goal};

/// Cost to the goal of every graph node, in metres; `f32::INFINITY` where the goal is unreachable.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeCosts(pub Vec<f32>);

impl NodeCosts {
    pub fn as_slice(&self) -> &[f32] {
        &self.0
    }

    pub fn get(&self, node: u32) -> f32 {
        self.0.get(node as usize).copied().unwrap_or(f32::INFINITY)
    }

    pub fn reachable_count(&self) -> usize {
        self.0.iter().filter(|c| c.is_finite()).count()
    }
}

/// Where the search starts: nodes with their initial costs.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalSources {
    pub nodes: Vec<(u32, f32)>,
    /// True when the region had no node and its centroid was joined to the frame's nodes.
    pub via_centroid: bool,
}

impl GoalSources {
    /// Resolves a goal region against the map. `goal_pointmap` is the goal frame's pointmap, needed
    /// only when the region contains no node (to find the region's 3D centroid).
    pub fn resolve(map: &PixelMap, goal: &Goal, goal_pointmap: Option<&Pointmap>) -> Result<Self, CoreError> {
        let frames = map.frame_count() as u32;
        if goal.frame >= frames {
            return Err(CoreError::GoalFrame {
                frame: goal.frame,
                frames,
            });
        }
        if goal.pixels.is_empty() {
            return Err(CoreError::EmptyGoal);
        }
        let size = map.image_size();
        if let Some(p) = goal.pixels.iter().find(|p| !size.contains(**p)) {
            return Err(CoreError::GoalPixel {
                x: p.x,
                y: p.y,
                width: size.width,
                height: size.height,
            });
        }
        let region: HashSet<u32> = goal.pixels.iter().map(|&p| size.index(p)).collect();
        let members = map.frame_members(goal.frame);
        let mut nodes: Vec<(u32, f32)> = members
            .clone()
            .filter(|&m| region.contains(&map.member_pixel[m]))
            .map(|m| (map.member_node(m), 0.0))
            .collect();
        if !nodes.is_empty() {
            nodes.sort_unstable_by_key(|n| n.0);
            nodes.dedup_by_key(|n| n.0);
            return Ok(Self {
                nodes,
                via_centroid: false,
            });
        }
        if members.is_empty() {
            return Err(CoreError::GoalFrameWithoutNodes { frame: goal.frame });
        }
        let centroid = goal_pointmap
            .and_then(|pm| region_centroid(pm, &region))
            .ok_or(CoreError::GoalWithoutGeometry { frame: goal.frame })?;
        let nodes = members
            .map(|m| (map.member_node(m), distance(&centroid, &map.member_point[m])))
            .collect();
        Ok(Self {
            nodes,
            via_centroid: true,
        })
    }
}

fn region_centroid(pm: &Pointmap, region: &HashSet<u32>) -> Option<Point3> {
    let mut sum = [0f64; 3];
    let mut count = 0usize;
    let mut sorted: Vec<u32> = region.iter().copied().collect();
    sorted.sort_unstable(); // summation order fixed, so the centroid is reproducible
    for idx in sorted {
        if let Some(p) = pm.valid_at(idx) {
            for k in 0..3 {
                sum[k] += p[k] as f64;
            }
            count += 1;
        }
    }
    (count > 0).then(|| {
        let n = count as f64;
        [(sum[0] / n) as f32, (sum[1] / n) as f32, (sum[2] / n) as f32]
    })
}

/// Multi-source Dijkstra: every node's least cost to any source (sources start at their own cost).
///
/// Half the edges of a pixel map are zero-cost correspondences; a node reached through one has the
/// same cost as the node being settled, so it is settled right away from a stack instead of going
/// through the heap.
pub fn dijkstra(graph: &CsrGraph, sources: &[(u32, f32)]) -> NodeCosts {
    let n = graph.node_count();
    let mut cost = vec![f32::INFINITY; n];
    let mut done = vec![false; n];
    // Non-negative f32 order like their bit patterns: pack (cost, node) into one u64 key.
    let key = |c: f32, v: u32| ((c.to_bits() as u64) << 32) | v as u64;
    let mut heap = QuaternaryHeap::with_capacity(n / 4 + sources.len());
    for &(v, c) in sources {
        let c = c.max(0.0);
        if (v as usize) < n && c < cost[v as usize] {
            cost[v as usize] = c;
            heap.push(key(c, v));
        }
    }
    let mut same_cost: Vec<u32> = Vec::new();
    while let Some(k) = heap.pop() {
        same_cost.push((k & 0xffff_ffff) as u32);
        while let Some(v) = same_cost.pop() {
            if done[v as usize] {
                continue;
            }
            done[v as usize] = true;
            let cv = cost[v as usize];
            for arc in graph.row(v) {
                let c = cv + arc.weight;
                let t = arc.target as usize;
                if c < cost[t] {
                    cost[t] = c;
                    if c == cv {
                        same_cost.push(arc.target);
                    } else {
                        heap.push(key(c, arc.target));
                    }
                }
            }
        }
    }
    NodeCosts(cost)
}

/// A min-heap of `u64` keys with four children per node: half the depth of a binary heap, and a
/// node's children share a cache line, so the sift-down after each pop (the search's main cost)
/// touches fewer lines.
#[derive(Debug)]
struct QuaternaryHeap {
    keys: Vec<u64>,
}

impl QuaternaryHeap {
    fn with_capacity(capacity: usize) -> Self {
        Self {
            keys: Vec::with_capacity(capacity),
        }
    }

    fn push(&mut self, key: u64) {
        let mut at = self.keys.len();
        self.keys.push(key);
        while at > 0 {
            let parent = (at - 1) / 4;
            if self.keys[parent] <= key {
                break;
            }
            self.keys[at] = self.keys[parent];
            at = parent;
        }
        self.keys[at] = key;
    }

    fn pop(&mut self) -> Option<u64> {
        let last = self.keys.pop()?;
        let Some(&top) = self.keys.first() else {
            return Some(last);
        };
        // Sift `last` down from the root.
        let len = self.keys.len();
        let mut at = 0;
        loop {
            let first = 4 * at + 1;
            if first >= len {
                break;
            }
            let end = (first + 4).min(len);
            let (mut child, mut least) = (first, self.keys[first]);
            for c in first + 1..end {
                if self.keys[c] < least {
                    (child, least) = (c, self.keys[c]);
                }
            }
            if last <= least {
                break;
            }
            self.keys[at] = least;
            at = child;
        }
        self.keys[at] = last;
        Some(top)
    }
}

/// Bellman–Ford on the same graph: the brute-force reference for [`dijkstra`].
pub fn bellman_ford(graph: &CsrGraph, sources: &[(u32, f32)]) -> NodeCosts {
    let n = graph.node_count();
    let mut cost = vec![f32::INFINITY; n];
    for &(v, c) in sources {
        if (v as usize) < n {
            cost[v as usize] = cost[v as usize].min(c.max(0.0));
        }
    }
    for _ in 0..n {
        let mut changed = false;
        for (a, b, w) in graph.undirected_edges() {
            for (from, to) in [(a, b), (b, a)] {
                let c = cost[from as usize] + w;
                if c < cost[to as usize] {
                    cost[to as usize] = c;
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    NodeCosts(cost)
}

impl PixelMap {
    /// Cost to the goal for every node.
    pub fn plan(&self, goal: &Goal, goal_pointmap: Option<&Pointmap>) -> Result<NodeCosts, CoreError> {
        let sources = GoalSources::resolve(self, goal, goal_pointmap)?;
        Ok(dijkstra(&self.graph, &sources.nodes))
    }

    /// Cost of each member of one frame (its node's cost), aligned with [`PixelMap::frame_points`].
    pub fn frame_member_costs(&self, frame: u32, costs: &NodeCosts) -> Vec<f32> {
        self.frame_members(frame)
            .map(|m| costs.get(self.member_node(m)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::BuildOptions;
    use crate::synthetic::{SceneSpec, synthetic_teach_run};
    use proptest::prelude::*;

    /// Node count, undirected edges and sources.
    type RandomGraph = (usize, Vec<(u32, u32, f32)>, Vec<(u32, f32)>);

    fn random_graph() -> impl Strategy<Value = RandomGraph> {
        (1usize..60).prop_flat_map(|n| {
            let edge = (0..n as u32, 0..n as u32, prop_oneof![Just(0.0f32), 0.0f32..5.0]);
            (
                Just(n),
                prop::collection::vec(edge, 0..n * 3),
                prop::collection::vec((0..n as u32, prop_oneof![Just(0.0f32), 0.0f32..2.0]), 1..4),
            )
        })
    }

    proptest! {
        #[test]
        fn dijkstra_equals_bellman_ford((n, edges, sources) in random_graph()) {
            let mut edges: Vec<_> = edges.into_iter().filter(|e| e.0 != e.1).collect();
            let graph = CsrGraph::from_edges(n, &mut edges);
            prop_assert_eq!(dijkstra(&graph, &sources), bellman_ford(&graph, &sources));
        }

        /// Pushes and pops in any order give what the standard library's heap gives.
        #[test]
        fn quaternary_heap_pops_like_a_binary_heap(ops in prop::collection::vec(prop::option::of(0u64..64), 0..400)) {
            let mut ours = QuaternaryHeap::with_capacity(4);
            let mut reference = std::collections::BinaryHeap::new();
            for op in ops {
                match op {
                    Some(key) => {
                        ours.push(key);
                        reference.push(std::cmp::Reverse(key));
                    }
                    None => prop_assert_eq!(ours.pop(), reference.pop().map(|r| r.0)),
                }
            }
            while let Some(std::cmp::Reverse(key)) = reference.pop() {
                prop_assert_eq!(ours.pop(), Some(key));
            }
            prop_assert_eq!(ours.pop(), None);
        }
    }

    #[test]
    fn dijkstra_equals_bellman_ford_on_a_built_map() {
        let scene = synthetic_teach_run(&SceneSpec::small(10));
        let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
        let sources = GoalSources::resolve(&map, &scene.goal, Some(&scene.run.pointmaps[9])).unwrap();
        let fast = dijkstra(map.graph(), &sources.nodes);
        assert_eq!(fast, bellman_ford(map.graph(), &sources.nodes));
        assert!(
            fast.reachable_count() > map.node_count() / 2,
            "most of a connected run is reachable"
        );
    }

    #[test]
    fn goal_without_nodes_is_joined_through_its_centroid() {
        let scene = synthetic_teach_run(&SceneSpec::small(6));
        let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
        let frame = 5u32;
        let node_pixels: HashSet<u32> = map.frame_pixels(frame).iter().copied().collect();
        let size = map.image_size();
        let pixel = (0..size.pixel_count() as u32)
            .find(|i| !node_pixels.contains(i) && scene.run.pointmaps[5].valid_at(*i).is_some())
            .unwrap();
        let goal = Goal {
            frame,
            pixels: vec![size.pixel(pixel)],
        };
        let pm = &scene.run.pointmaps[5];
        let sources = GoalSources::resolve(&map, &goal, Some(pm)).unwrap();
        assert!(sources.via_centroid);
        assert_eq!(sources.nodes.len(), map.frame_members(frame).len());
        let c = pm.valid_at(pixel).unwrap();
        for (&(node, cost), p) in sources.nodes.iter().zip(map.frame_points(frame)) {
            assert_eq!(
                node as usize,
                map.frame_members(frame).start + sources.nodes.iter().position(|s| s.0 == node).unwrap()
            );
            assert_eq!(cost, distance(&c, p));
        }
        // Without the pointmap the centroid cannot be found: a clear error, not a silent empty plan.
        assert!(matches!(
            GoalSources::resolve(&map, &goal, None),
            Err(CoreError::GoalWithoutGeometry { frame: 5 })
        ));
    }

    #[test]
    fn bad_goals_are_refused() {
        let scene = synthetic_teach_run(&SceneSpec::small(4));
        let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
        let px = |x, y| crate::geometry::Pixel::new(x, y);
        let cases = [
            (
                Goal {
                    frame: 9,
                    pixels: vec![px(1, 1)],
                },
                "not in the map",
            ),
            (
                Goal {
                    frame: 0,
                    pixels: vec![],
                },
                "empty",
            ),
            (
                Goal {
                    frame: 0,
                    pixels: vec![px(64, 0)],
                },
                "outside",
            ),
        ];
        for (goal, text) in cases {
            let err = map.plan(&goal, None).unwrap_err().to_string();
            assert!(err.contains(text), "{err}");
        }
    }
}
