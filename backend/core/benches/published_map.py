#!/usr/bin/env python3
"""The published approach's map build and planning, in Python, timed on a teach bundle.

Written for this project (not taken from the published code) as the baseline of
`mast3r-nav bench map --published`, which writes the bundle, runs this script beside our own build
and compares the two in the same run. It builds the pixel graph the way the paper describes and its
Python code does it, with the libraries that code uses:

- nodes: the pixels of every pair's correspondences, each pair subsampled `[::10]`, that have a
  valid 3D point in both frames (node id: frame * H * W + pixel index);
- inter-frame edges: one zero-cost edge per correspondence (networkx merges repeats);
- intra-frame edges: the Euclidean minimum spanning tree of each frame's nodes over their 3D
  points (`scipy.sparse.csgraph.minimum_spanning_tree` on the matrix of their distances),
  weighted by distance;
- planning: Dijkstra (`networkx.single_source_dijkstra_path_length`) from a goal node joined to
  the goal region's nodes at cost 0 or, when the region holds none, to every node of its frame at
  the 3D distance from the region's centroid.

Reading the bundle is not timed (nor is it in ours). Prints one JSON line: node and edge counts,
the median build and Dijkstra seconds of `--repeats` runs, and with `--costs-out DIR` writes the
cost of every node (`nodes.npy` int32 (N, 2) [frame, pixel], `costs.npy` float32 (N,), +inf where
unreachable) and each frame's tree weight (`tree_weights.npy` float32 (frames,)) so the caller can
check that both implementations built the same graph.

usage: published_map.py BUNDLE [--repeats N] [--subsample S] [--costs-out DIR]
"""

import argparse
import json
import os
import statistics
import sys
import time

import networkx as nx
import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree


def load(bundle):
    with open(os.path.join(bundle, "meta.json")) as f:
        meta = json.load(f)
    width, height, frames = meta["width"], meta["height"], meta["frames"]
    pointmaps = [
        np.load(os.path.join(bundle, "pointmaps", f"{t:06d}.npy")).reshape(-1, 3) for t in range(frames)
    ]
    pairs = []
    match_dir = os.path.join(bundle, "matches")
    for name in sorted(os.listdir(match_dir)) if os.path.isdir(match_dir) else []:
        a, b = (int(part) for part in name[: -len(".npy")].split("_"))
        pairs.append((a, b, np.load(os.path.join(match_dir, name))))
    with open(os.path.join(bundle, "goal.json")) as f:
        goal = json.load(f)
    return width, height, pointmaps, pairs, goal


def distances(points):
    """All pairwise distances of float32 points, in float32 and in the order ours computes them: the
    edge weights ours uses, so that both trees weigh the same to the rounding of their sums
    (`distance_matrix` works in float64). Exactly tied distances may still give another tree of
    the same weight."""
    d = points[:, None, :] - points[None, :, :]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def valid(points):
    return np.isfinite(points).all(axis=1) & (points[:, 2] > 0)


def build(width, height, pointmaps, pairs, subsample):
    pixels_per_frame = width * height
    graph = nx.Graph()
    frame_pixels = [[] for _ in pointmaps]
    inter_edges = 0
    for a, b, matches in pairs:
        rows = matches[::subsample]
        pa = rows[:, 1] * width + rows[:, 0]
        pb = rows[:, 3] * width + rows[:, 2]
        keep = valid(pointmaps[a][pa]) & valid(pointmaps[b][pb])
        pa, pb = pa[keep], pb[keep]
        graph.add_edges_from(zip((a * pixels_per_frame + pa).tolist(), (b * pixels_per_frame + pb).tolist()), weight=0.0)
        inter_edges += len(pa)
        frame_pixels[a].append(pa)
        frame_pixels[b].append(pb)
    intra_edges = 0
    tree_weights = np.zeros(len(pointmaps))
    for t, pieces in enumerate(frame_pixels):
        if not pieces:
            continue
        pixels = np.unique(np.concatenate(pieces))
        if len(pixels) < 2:
            continue
        tree = minimum_spanning_tree(distances(pointmaps[t][pixels])).tocoo()
        ids = t * pixels_per_frame + pixels
        graph.add_weighted_edges_from(zip(ids[tree.row].tolist(), ids[tree.col].tolist(), tree.data.tolist()))
        intra_edges += tree.nnz
        tree_weights[t] = tree.data.astype(np.float64).sum()
    return graph, inter_edges, intra_edges, tree_weights


GOAL = -1  # a node id no pixel has


def add_goal(graph, goal, width, height, pointmaps):
    """Joins a goal node to the goal region's nodes at cost 0 or, when the region holds none, to
    every node of the goal frame at its 3D distance from the region's centroid (as ours does)."""
    frame = goal["frame"]
    base = frame * width * height
    region = sorted({y * width + x for x, y in goal["pixels"]})
    inside = [base + p for p in region if base + p in graph]
    if inside:
        graph.add_weighted_edges_from((GOAL, n, 0.0) for n in inside)
        return
    points = pointmaps[frame][region]
    points = points[valid(points)].astype(np.float64)
    if len(points) == 0:
        sys.exit("the goal region has no node and no 3D point")
    centroid = points.mean(axis=0).astype(np.float32).astype(np.float64)
    members = [n for n in graph if base <= n < base + width * height]
    if not members:
        sys.exit("the goal frame has no node")
    pixels = np.array(members) - base
    lengths = np.linalg.norm(pointmaps[frame][pixels].astype(np.float64) - centroid, axis=1)
    graph.add_weighted_edges_from(zip([GOAL] * len(members), members, lengths.tolist()))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--subsample", type=int, default=10)
    parser.add_argument("--costs-out")
    args = parser.parse_args()

    width, height, pointmaps, pairs, goal = load(args.bundle)
    build_times, dijkstra_times = [], []
    for _ in range(max(args.repeats, 1)):
        clock = time.perf_counter()
        graph, inter_edges, intra_edges, tree_weights = build(width, height, pointmaps, pairs, args.subsample)
        build_times.append(time.perf_counter() - clock)
        add_goal(graph, goal, width, height, pointmaps)
        clock = time.perf_counter()
        costs = nx.single_source_dijkstra_path_length(graph, GOAL)
        dijkstra_times.append(time.perf_counter() - clock)
        graph.remove_node(GOAL)
        del costs[GOAL]

    if args.costs_out:
        nodes = np.array(sorted(graph.nodes), dtype=np.int64)
        frames, pixels = np.divmod(nodes, width * height)
        np.save(os.path.join(args.costs_out, "nodes.npy"), np.stack([frames, pixels], axis=1).astype(np.int32))
        values = np.array([costs.get(int(n), np.inf) for n in nodes], dtype=np.float32)
        np.save(os.path.join(args.costs_out, "costs.npy"), values)
        np.save(os.path.join(args.costs_out, "tree_weights.npy"), tree_weights.astype(np.float32))

    print(
        json.dumps(
            {
                "implementation": "python networkx + scipy + numpy",
                "versions": {
                    "python": sys.version.split()[0],
                    "networkx": nx.__version__,
                    "scipy": __import__("scipy").__version__,
                    "numpy": np.__version__,
                },
                "nodes": graph.number_of_nodes(),
                "edges": graph.number_of_edges(),
                "inter_correspondences": inter_edges,
                "intra_edges": intra_edges,
                "reachable_nodes": len(costs),
                "build_seconds": statistics.median(build_times),
                "dijkstra_seconds": statistics.median(dijkstra_times),
                "repeats": len(build_times),
            }
        )
    )


if __name__ == "__main__":
    main()
