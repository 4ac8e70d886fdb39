//! `bench map --published`: our map build and Dijkstra beside the published approach in Python
//! (networkx + scipy + numpy; `backend/core/benches/published_map.py`, written for this project) on
//! the same teach bundle, in the same run, with the two implementations' graphs checked to be the
//! same and their node costs compared.

use std::path::Path;
use std::process::Command;

use anyhow::{Context, Result, bail, ensure};
use mnav_bundle::npy::read_npy;
use mnav_core::{BuildOptions, PixelMap};
use serde_json::{Value, json};

use super::{median, median_seconds, scene};

/// The baseline, carried in the binary so that the benchmark needs no checkout beside it.
const SCRIPT: &str = include_str!("../../../core/benches/published_map.py");
/// Frames of the published comparison's bundle (Table III's smallest scene).
const FRAMES: usize = 178;
/// Correspondences per pair of the denser bundle: about 52k nodes over the 178 frames, 290 a frame.
const MATCHES_PER_PAIR: usize = 520;
/// Largest difference allowed between the two implementations' spanning-tree weights per frame,
/// relative: ours sums f32 distances in f64 here, theirs the same f32 distances.
const TREE_TOLERANCE: f64 = 1e-5;

/// Checks before any benchmark runs that `python` can run the baseline.
pub fn check_python(python: &str) -> Result<()> {
    let output = Command::new(python)
        .args(["-c", "import numpy, scipy, networkx"])
        .output()
        .with_context(|| format!("running {python} (the baseline needs numpy, scipy and networkx)"))?;
    ensure!(
        output.status.success(),
        "{python} cannot import numpy, scipy and networkx, which the baseline needs: {}",
        String::from_utf8_lossy(&output.stderr).trim()
    );
    Ok(())
}

/// Writes the bundle, times ours (before and after the Python runs, so that both see the same
/// machine), runs the baseline once with `repeats` runs of its own, and checks that both built the
/// same graph (see [`check_agreement`]).
pub fn published(python: &str, repeats: usize, quick: bool) -> Result<Value> {
    let dir = tempfile::tempdir().context("creating a folder for the bundle")?;
    let bundle = dir.path().join("bundle");
    let synthetic = scene(if quick { 24 } else { FRAMES }, MATCHES_PER_PAIR, quick);
    mnav_bundle::write_teach_bundle(&bundle, &synthetic.run, Some(&synthetic.goal), None)
        .context("writing the comparison's teach bundle")?;
    drop(synthetic);
    // Both implementations read the same files.
    let loaded = mnav_bundle::load_teach_bundle(&bundle).context("reading the bundle back")?;
    let goal = loaded.goal.context("the bundle has no goal")?;
    let goal_pointmap = &loaded.run.pointmaps[goal.frame as usize];

    let mut ours = Vec::new();
    let mut time_ours = || -> Result<(PixelMap, mnav_core::NodeCosts)> {
        let mut last = None;
        let seconds = median_seconds(repeats, || {
            if let Ok(map) = PixelMap::build(&loaded.run, &BuildOptions::default())
                && let Ok(costs) = map.plan(&goal, Some(goal_pointmap))
            {
                last = Some((map, costs));
            }
        });
        ours.push(seconds);
        last.context("our build or plan failed on the comparison's bundle")
    };
    let (map, costs) = time_ours()?;
    let script = dir.path().join("published_map.py");
    std::fs::write(&script, SCRIPT).context("writing the baseline script")?;
    let costs_dir = dir.path().join("costs");
    std::fs::create_dir(&costs_dir)?;
    let output = Command::new(python)
        .arg(&script)
        .arg(&bundle)
        .args(["--repeats", &repeats.to_string(), "--costs-out"])
        .arg(&costs_dir)
        .output()
        .with_context(|| format!("running {python} (the baseline needs numpy, scipy and networkx)"))?;
    if !output.status.success() {
        bail!(
            "the Python baseline failed ({}): {}",
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        );
    }
    let stdout = String::from_utf8_lossy(&output.stdout);
    let theirs: Value = stdout
        .lines()
        .last()
        .context("the Python baseline printed nothing")
        .and_then(|line| serde_json::from_str(line).context("the Python baseline's report is not JSON"))?;
    time_ours()?;

    let agreement = check_agreement(&map, &costs, &costs_dir)?;
    let seconds = |v: &Value, key: &str| v[key].as_f64().unwrap_or(f64::NAN);
    let python_total = seconds(&theirs, "build_seconds") + seconds(&theirs, "dijkstra_seconds");
    let ours_total = median(&mut ours.clone());
    Ok(json!({
        "frames": map.frame_count(),
        "nodes": map.node_count(),
        "edges": map.edge_count(),
        "ours_build_and_dijkstra_seconds": ours,
        "python": theirs,
        "python_build_and_dijkstra_seconds": python_total,
        "speedup": python_total / ours_total,
        "agreement": agreement,
    }))
}

/// Checks that both built the same graph: the same nodes (by frame and pixel), reachable alike,
/// and every frame's spanning tree of the same total weight. Costs are compared and reported, not
/// held to a tolerance: synthetic frames have exactly tied distances (regular structures), where
/// two minimum spanning trees of equal weight may pick different edges, and a path through a
/// different tree may be a few percent longer or shorter.
fn check_agreement(map: &PixelMap, costs: &mnav_core::NodeCosts, dir: &Path) -> Result<Value> {
    let nodes = read_npy::<i32>(&dir.join("nodes.npy"))?;
    let theirs = read_npy::<f32>(&dir.join("costs.npy"))?;
    let their_trees = read_npy::<f32>(&dir.join("tree_weights.npy"))?;
    ensure!(
        nodes.shape.len() == 2 && nodes.shape[1] == 2 && nodes.shape[0] == theirs.data.len(),
        "the baseline's nodes.npy and costs.npy do not match"
    );
    ensure!(
        their_trees.data.len() == map.frame_count(),
        "the baseline reports {} frames' trees, ours has {} frames",
        their_trees.data.len(),
        map.frame_count()
    );
    let mut cost_at = std::collections::HashMap::new();
    let mut frame_of_node = vec![0u32; map.node_count()];
    for frame in 0..map.frame_count() as u32 {
        for (member, &pixel) in map.frame_members(frame).zip(map.frame_pixels(frame)) {
            let node = map.member_node(member);
            cost_at.insert((frame, pixel), costs.get(node));
            frame_of_node[node as usize] = frame;
        }
    }
    ensure!(
        cost_at.len() == theirs.data.len(),
        "node counts differ: ours {}, the baseline's {}",
        cost_at.len(),
        theirs.data.len()
    );
    let mut our_trees = vec![0f64; map.frame_count()];
    for (a, b, w) in map.graph().undirected_edges() {
        let frame = frame_of_node[a as usize];
        if frame == frame_of_node[b as usize] && w > 0.0 {
            our_trees[frame as usize] += f64::from(w);
        }
    }
    let tree_difference = our_trees
        .iter()
        .zip(&their_trees.data)
        .map(|(&ours, &theirs)| (ours - f64::from(theirs)).abs() / (1.0 + ours))
        .fold(0f64, f64::max);
    ensure!(
        tree_difference <= TREE_TOLERANCE,
        "the spanning trees differ in weight by up to {tree_difference:.2e} of a frame's (allowed {TREE_TOLERANCE:.0e})"
    );
    let mut differences = Vec::with_capacity(theirs.data.len());
    let mut reachability_differs = 0usize;
    for (row, &their) in nodes.data.chunks_exact(2).zip(&theirs.data) {
        let (frame, pixel) = (row[0] as u32, row[1] as u32);
        let Some(&our) = cost_at.get(&(frame, pixel)) else {
            bail!("the baseline has node (frame {frame}, pixel {pixel}), which ours has not");
        };
        if our.is_finite() != their.is_finite() {
            reachability_differs += 1;
        } else if our.is_finite() {
            differences.push((f64::from(our) - f64::from(their)).abs() / (1.0 + f64::from(our)));
        }
    }
    ensure!(
        reachability_differs == 0,
        "{reachability_differs} nodes are reachable in one implementation only"
    );
    differences.sort_by(f64::total_cmp);
    let quantile = |q: f64| {
        differences
            .get(((differences.len() as f64 - 1.0) * q) as usize)
            .copied()
    };
    Ok(json!({
        "nodes": cost_at.len(),
        "largest_tree_weight_difference": tree_difference,
        "relative_cost_difference": {"median": quantile(0.5), "p99": quantile(0.99), "max": quantile(1.0)},
        "nodes_within_1e-4": differences.iter().filter(|&&d| d <= 1e-4).count(),
    }))
}
