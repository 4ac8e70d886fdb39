//! The `mast3r-nav map` commands end to end: a bundle on disk in, map files, costs and costmaps out,
//! each compared with the library computing the same thing in memory.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

use mnav_bundle::npy::read_npy;
use mnav_core::synthetic::{SceneSpec, SyntheticScene, synthetic_query, synthetic_teach_run};
use mnav_core::{BuildOptions, ImageSize, IntraStrategy, PixelMap, Pointmap};
use mnav_protocol::{CostmapReport, MapBuildReport, PlanReport};

fn mast3r_nav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .args(args)
        .output()
        .expect("run mast3r-nav")
}

fn ok(args: &[&str]) -> String {
    let out = mast3r_nav(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn fails(args: &[&str]) -> String {
    let out = mast3r_nav(args);
    assert!(!out.status.success(), "{args:?} should fail");
    String::from_utf8(out.stderr).unwrap()
}

fn last_json<T: serde::de::DeserializeOwned>(stdout: &str) -> T {
    serde_json::from_str(stdout.lines().last().expect("a last line")).expect("last line is the JSON report")
}

fn scene_bundle(dir: &Path) -> SyntheticScene {
    let scene = synthetic_teach_run(&SceneSpec::small(12));
    mnav_bundle::write_teach_bundle(dir, &scene.run, Some(&scene.goal), None).unwrap();
    scene
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn build_plan_and_costmap_agree_with_the_library() {
    let tmp = tempfile::tempdir().unwrap();
    let bundle = tmp.path().join("bundle");
    let scene = scene_bundle(&bundle);
    let map_path = tmp.path().join("map.mnavmap");
    let b = bundle.to_str().unwrap();
    let m = map_path.to_str().unwrap();

    let report: MapBuildReport = last_json(&ok(&["map", "build", b, "--out", m, "--json"]));
    let expected = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
    assert_eq!(report.nodes as usize, expected.node_count());
    assert_eq!(report.intra_edges as usize, expected.stats().intra_edges);
    assert_eq!(report.inter_edges as usize, expected.stats().inter_edges);
    assert_eq!(report.bytes, std::fs::metadata(&map_path).unwrap().len());
    for stage in ["load", "nodes", "intra", "csr", "save"] {
        assert!(report.seconds.contains_key(stage), "missing stage {stage}");
    }

    let costs_path = tmp.path().join("costs.npy");
    let frame_dir = tmp.path().join("frame_costmaps");
    let plan: PlanReport = last_json(&ok(&[
        "map",
        "plan",
        m,
        "--json",
        "--out",
        costs_path.to_str().unwrap(),
        "--frame-costmaps",
        frame_dir.to_str().unwrap(),
    ]));
    let goal_pm = &scene.run.pointmaps[scene.goal.frame as usize];
    let costs = expected.plan(&scene.goal, Some(goal_pm)).unwrap();
    assert_eq!(plan.reachable_nodes as usize, costs.reachable_count());
    assert!(plan.seconds.contains_key("dijkstra"));
    let written = read_npy::<f32>(&costs_path).unwrap();
    assert_eq!(written.shape, vec![expected.node_count()]);
    assert_eq!(bits(&written.data), bits(&costs.0));
    let frame3 = read_npy::<f32>(&frame_dir.join("000003.npy")).unwrap();
    assert_eq!(frame3.shape, vec![48, 64]);
    assert_eq!(
        bits(&frame3.data),
        bits(&expected.frame_costmap(3, &scene.run.pointmaps[3], &costs).costs)
    );

    let query = synthetic_query(&scene, 6, 0.1, 0.05, ImageSize::new(64, 48), 2, 150);
    let query_dir = tmp.path().join("q");
    mnav_bundle::write_query(&query_dir, &query).unwrap();
    let out = tmp.path().join("costmap.npy");
    let report: CostmapReport = last_json(&ok(&[
        "map",
        "costmap",
        m,
        "--query",
        query_dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]));
    let refs: Vec<&Pointmap> = query
        .references
        .iter()
        .map(|r| &scene.run.pointmaps[r.frame as usize])
        .collect();
    let result = expected.query_costmap(&query, &refs, &costs).unwrap();
    assert_eq!(report.reference_frame, result.reference_frame);
    assert_eq!(report.medians.len(), query.references.len());
    assert!(report.seconds.contains_key("costmap"));
    let costmap = read_npy::<f32>(&out).unwrap();
    assert_eq!(costmap.shape, vec![48, 64]);
    assert_eq!(bits(&costmap.data), bits(&result.costmap.costs));
}

#[test]
fn strategies_and_merging_from_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let bundle = tmp.path().join("bundle");
    let scene = scene_bundle(&bundle);
    let b = bundle.to_str().unwrap();
    let mut reachable = Vec::new();
    for intra in IntraStrategy::ALL {
        for merge in [false, true] {
            let map = tmp.path().join(format!("{intra}-{merge}.mnavmap"));
            let m = map.to_str().unwrap();
            let mut args = vec![
                "map",
                "build",
                b,
                "--out",
                m,
                "--json",
                "--intra",
                intra.name(),
                "--subsample",
                "3",
            ];
            if merge {
                args.push("--merge");
            }
            let report: MapBuildReport = last_json(&ok(&args));
            let options = BuildOptions {
                intra,
                merge,
                subsample: 3,
                min_confidence: None,
            };
            assert_eq!(
                report.nodes as usize,
                PixelMap::build(&scene.run, &options).unwrap().node_count()
            );
            let plan: PlanReport = last_json(&ok(&["map", "plan", m, "--json"]));
            reachable.push((merge, plan));
        }
    }
    // Merging shrinks the node count but reaches the same members: every plan reaches all nodes here.
    for (_, plan) in &reachable {
        assert_eq!(plan.reachable_nodes, plan.nodes.unwrap());
    }
    let inspect = ok(&[
        "map",
        "inspect",
        tmp.path().join("emst-true.mnavmap").to_str().unwrap(),
        "--json",
    ]);
    let summary: serde_json::Value = last_json(&inspect);
    assert_eq!(summary["merged"], true);
    assert_eq!(summary["intra"], "emst");
    assert_eq!(summary["subsample"], 3);
}

#[test]
fn bad_input_is_refused_with_the_file_and_rule_named() {
    let tmp = tempfile::tempdir().unwrap();
    let bundle = tmp.path().join("bundle");
    scene_bundle(&bundle);
    let b = bundle.to_str().unwrap();
    let map = tmp.path().join("map.mnavmap");
    let m = map.to_str().unwrap();

    // A pointmap of the wrong dtype.
    let broken = tmp.path().join("broken");
    scene_bundle(&broken);
    mnav_bundle::write_npy_i32(&broken.join("pointmaps/000004.npy"), &[48, 64], &vec![0; 48 * 64]).unwrap();
    let err = fails(&["map", "build", broken.to_str().unwrap(), "--out", m]);
    assert!(err.contains("000004.npy") && err.contains("float32"), "{err}");
    // A missing pointmap.
    std::fs::remove_file(broken.join("pointmaps/000004.npy")).unwrap();
    let err = fails(&["map", "build", broken.to_str().unwrap(), "--out", m]);
    assert!(err.contains("000004.npy"), "{err}");
    assert!(!map.exists(), "a refused build writes no map");

    // Bad option values.
    let err = fails(&["map", "build", b, "--out", m, "--intra", "voronoi"]);
    assert!(err.contains("voronoi"), "{err}");
    let err = fails(&["map", "build", b, "--out", m, "--subsample", "0"]);
    assert!(err.contains("subsample"), "{err}");
    let err = fails(&["map", "build", b, "--out", m, "--min-confidence", "2"]);
    assert!(err.contains("conf"), "{err}");

    // A truncated and a corrupted map file.
    ok(&["map", "build", b, "--out", m]);
    let bytes = std::fs::read(&map).unwrap();
    let cut = tmp.path().join("cut.mnavmap");
    std::fs::write(&cut, &bytes[..bytes.len() - 7]).unwrap();
    let err = fails(&["map", "plan", cut.to_str().unwrap()]);
    assert!(err.contains("truncated") && err.contains("cut.mnavmap"), "{err}");
    let mut flipped = bytes.clone();
    let last = flipped.len() - 3;
    flipped[last] ^= 1;
    let bad = tmp.path().join("bad.mnavmap");
    std::fs::write(&bad, &flipped).unwrap();
    let err = fails(&["map", "plan", bad.to_str().unwrap()]);
    assert!(err.contains("corrupted"), "{err}");

    // A goal outside the map, and a map whose bundle has gone.
    let goal = tmp.path().join("goal.json");
    std::fs::write(&goal, r#"{"frame": 99, "pixels": [[1, 1]]}"#).unwrap();
    let err = fails(&["map", "plan", m, "--goal", goal.to_str().unwrap()]);
    assert!(err.contains("goal.json") && err.contains("99"), "{err}");
    let moved = tmp.path().join("moved");
    std::fs::rename(&bundle, &moved).unwrap();
    let err = fails(&["map", "plan", m]);
    assert!(err.contains("--bundle"), "{err}");
    ok(&["map", "plan", m, "--bundle", moved.to_str().unwrap()]);
}

#[test]
fn every_subcommand_has_help() {
    for args in [
        vec!["--help"],
        vec!["map", "--help"],
        vec!["map", "build", "--help"],
        vec!["map", "plan", "--help"],
        vec!["map", "costmap", "--help"],
        vec!["map", "inspect", "--help"],
        vec!["bench", "--help"],
        vec!["bench", "map", "--help"],
        vec!["bench", "sim", "--help"],
        vec!["bench", "mast3r", "--help"],
        vec!["match", "--help"],
        vec!["sim", "--help"],
        vec!["sim", "bundle", "--help"],
        vec!["sim", "episode", "--help"],
        vec!["serve", "--help"],
        vec!["sim-robot", "--help"],
        vec!["robot", "--help"],
        vec!["robot", "list", "--help"],
        vec!["robot", "echo", "--help"],
        vec!["robot", "drive", "--help"],
        vec!["train", "data", "--help"],
        vec!["train", "fit", "--help"],
        vec!["eval", "--help"],
        vec!["bench", "nav", "--help"],
        vec!["bench", "link", "--help"],
        vec!["bench", "rgbd-map", "--help"],
    ] {
        let out = ok(&args);
        assert!(out.contains("Usage"), "{args:?}: {out}");
    }
    // The bare command is the server (tested in cli_serve.rs).
}

#[test]
fn bench_rgbd_map_times_each_stage_of_a_small_build() {
    let out = ok(&[
        "bench",
        "rgbd-map",
        "--scene",
        "procedural:3:small",
        "--frames",
        "12",
        "--json",
    ]);
    let report: serde_json::Value = last_json(&out);
    assert_eq!(report["bench"], "rgbd-map");
    assert_eq!(report["frames"], 12);
    // Twelve frames, each with its next three: 9·3 + 2 + 1 pairs.
    assert_eq!(report["pairs"], 30);
    assert!(report["matches"].as_u64().unwrap() > 1000, "{report}");
    let stages = &report["stages"];
    let sum: f64 = ["read_png", "features", "pointmaps_and_matches", "graph"]
        .iter()
        .map(|s| stages[*s].as_f64().unwrap())
        .sum();
    assert!(sum <= report["seconds"].as_f64().unwrap() + 1e-6, "{report}");
}

#[test]
fn bench_map_quick_prints_a_json_table() {
    let out = ok(&["bench", "map", "--quick", "--repeats", "1", "--json"]);
    let report: serde_json::Value = last_json(&out);
    assert_eq!(report["bench"], "map");
    assert_eq!(report["table3"].as_array().unwrap().len(), 2);
    for strategy in ["emst", "delaunay", "exhaustive"] {
        assert!(report["table2"][strategy]["nodes"].as_u64().unwrap() > 0);
    }
    for d in report["dense_costmap"].as_array().unwrap() {
        assert_eq!(d["max_abs_diff"], 0.0);
    }
}

/// `bench map --published`: the Python baseline (networkx + scipy + numpy) builds the same graph
/// from the same bundle as ours — the same nodes, the same tree weight in every frame, the same
/// reachability (checked inside the bench, which fails otherwise) — and nearly every node costs
/// the same (equal-weight trees may break exact ties differently).
#[test]
fn bench_map_published_builds_the_same_graph_as_the_python_baseline() {
    let out = ok(&[
        "bench",
        "map",
        "--quick",
        "--published",
        "--repeats",
        "1",
        "--json",
    ]);
    let report: serde_json::Value = last_json(&out);
    let p = &report["published"];
    let nodes = p["nodes"].as_u64().unwrap();
    assert!(nodes > 1000, "{p}");
    assert_eq!(p["python"]["nodes"].as_u64(), Some(nodes), "{p}");
    assert_eq!(p["python"]["edges"].as_u64(), p["edges"].as_u64(), "{p}");
    assert_eq!(p["python"]["reachable_nodes"].as_u64(), Some(nodes), "{p}");
    assert_eq!(p["agreement"]["nodes"].as_u64(), Some(nodes), "{p}");
    let same = p["agreement"]["nodes_within_1e-4"].as_u64().unwrap();
    assert!(same * 100 >= nodes * 99, "{p}");
    assert!(
        p["agreement"]["largest_tree_weight_difference"].as_f64().unwrap() <= 1e-5,
        "{p}"
    );
    assert_eq!(
        p["ours_build_and_dijkstra_seconds"].as_array().map(Vec::len),
        Some(2),
        "{p}"
    );

    let err = fails(&[
        "bench",
        "map",
        "--quick",
        "--published",
        "--python",
        "/nonexistent/python3",
    ]);
    assert!(
        err.contains("/nonexistent/python3") && err.contains("numpy, scipy and networkx"),
        "{err}"
    );
}
