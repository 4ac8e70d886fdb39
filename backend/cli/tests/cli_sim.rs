//! `mast3r-nav sim bundle` end to end: a procedural house driven, written as a teach bundle that the
//! map pipeline then builds, plans on and reaches the goal object through.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn mast3r_nav(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .args(args)
        .output()
        .expect("run mast3r-nav");
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn last_json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

#[test]
fn sim_bundle_feeds_the_map_pipeline() {
    let tmp = tempfile::tempdir().unwrap();
    let bundle = tmp.path().join("teach");
    let b = bundle.to_str().unwrap();
    let report = last_json(&mast3r_nav(&[
        "sim",
        "bundle",
        "--scene",
        "procedural:5:small",
        "--out",
        b,
        "--width",
        "128",
        "--height",
        "96",
        "--json",
    ]));
    let frames = report["frames"].as_u64().unwrap();
    assert!(frames >= 10, "{report}");
    assert!(report["matches"].as_u64().unwrap() > frames * 100);
    assert!(bundle.join("frames/000000.png").exists());
    assert!(
        bundle.join("goal.json").exists(),
        "a goal object is in view at the end of the route"
    );
    let loaded = mnav_bundle::load_teach_bundle(&bundle).unwrap();
    assert_eq!(loaded.meta.frames as u64, frames);
    assert_eq!(loaded.meta.width, 128);
    assert!(loaded.intrinsics.is_some());

    // The same command again gives the same bundle (determinism for a seed).
    let again = tmp.path().join("again");
    mast3r_nav(&[
        "sim",
        "bundle",
        "--scene",
        "procedural:5:small",
        "--out",
        again.to_str().unwrap(),
        "--width",
        "128",
        "--height",
        "96",
        "--no-images",
    ]);
    let second = mnav_bundle::load_teach_bundle(&again).unwrap();
    assert_eq!(second.run.pairs, loaded.run.pairs);
    assert_eq!(second.goal, loaded.goal);

    let map = tmp.path().join("teach.mnavmap");
    let build = last_json(&mast3r_nav(&[
        "map",
        "build",
        b,
        "--out",
        map.to_str().unwrap(),
        "--json",
    ]));
    assert!(build["nodes"].as_u64().unwrap() > 100);
    let plan = last_json(&mast3r_nav(&["map", "plan", map.to_str().unwrap(), "--json"]));
    // A teach route is one connected traversal: every node reaches the goal object.
    assert_eq!(plan["reachable_nodes"], plan["nodes"], "{plan}");
}

/// An episode localised by the RGB-D matcher on the rendered colour and depth (no oracle): the
/// robot finds itself on the map and drives toward the goal, the same way twice.
#[test]
fn sim_episode_with_the_rgbd_matcher_drives_toward_the_goal() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let out = tmp.path().join(name);
        last_json(&mast3r_nav(&[
            "sim",
            "episode",
            "--scene",
            "procedural:11:small",
            "--task",
            "imitate",
            "--controller",
            "analytic",
            "--matcher",
            "rgbd",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]))
    };
    let first = run("a");
    assert_eq!(first["matcher"], "rgbd", "{first}");
    assert_eq!(first, run("b"), "deterministic");
    let start = first["shortest_path"].as_f64().unwrap();
    let end = first["final_distance"].as_f64().unwrap();
    assert!(
        end < start - 1.0,
        "from {start:.2} m to {end:.2} m of the goal: {first}"
    );
}

#[test]
fn sim_episode_is_deterministic_and_the_expert_succeeds() {
    let tmp = tempfile::tempdir().unwrap();
    for task in ["imitate", "reverse"] {
        let run = |name: &str| {
            let out = tmp.path().join(format!("{task}-{name}"));
            let line = last_json(&mast3r_nav(&[
                "sim",
                "episode",
                "--scene",
                "procedural:11:small",
                "--task",
                task,
                "--out",
                out.to_str().unwrap(),
                "--json",
            ]));
            assert!(out.join("topdown.png").exists());
            let written: serde_json::Value =
                serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
            assert_eq!(written, line);
            line
        };
        let first = run("a");
        assert_eq!(first, run("b"), "same scene, task and seed give the same episode");
        assert_eq!(first["success"], true, "{first}");
        for key in [
            "spl",
            "soft_spl",
            "spl_published",
            "steps",
            "collisions",
            "path_length",
            "shortest_path",
        ] {
            assert!(first.get(key).is_some(), "summary lacks {key}");
        }
        // Only an object goal (Alt Goal) reports how far the robot ended from the object.
        assert!(first.get("final_object_distance").is_none(), "{first}");
        assert!(first["spl"].as_f64().unwrap() > 0.85);
    }
    let out = Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .args([
            "sim",
            "episode",
            "--scene",
            "procedural:1",
            "--task",
            "explore",
            "--out",
            "/nonexistent",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("explore"));
}

/// `MNAV_SIMD` caps the kernels' instruction set, the benchmarks say which ran, and a value that
/// is not a path is refused before any work.
#[test]
fn the_instruction_set_is_chosen_reported_and_checked() {
    let bench = |simd: &str| {
        Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
            .args([
                "bench",
                "sim",
                "--scene",
                "procedural:1:small",
                "--frames",
                "1",
                "--json",
            ])
            .env("MNAV_SIMD", simd)
            .output()
            .expect("run mast3r-nav")
    };
    let scalar = bench("scalar");
    assert!(
        scalar.status.success(),
        "{}",
        String::from_utf8_lossy(&scalar.stderr)
    );
    let report = last_json(&String::from_utf8(scalar.stdout).unwrap());
    assert_eq!(report["simd"], "scalar");
    let bad = bench("sse9");
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(
        stderr.contains("MNAV_SIMD") && stderr.contains("sse9"),
        "{stderr}"
    );
}

/// `sim export` writes a house the loader reads back, and refuses a mesh as its input.
#[test]
fn sim_export_writes_a_house_that_loads_back() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("house.glb");
    let report = last_json(&mast3r_nav(&[
        "sim",
        "export",
        "--scene",
        "procedural:4:small",
        "--out",
        out.to_str().unwrap(),
        "--storeys",
        "2",
        "--terrain",
        "--texels-per-metre",
        "5",
        "--json",
    ]));
    assert_eq!(report["floor_heights"].as_array().unwrap().len(), 2);
    let scene = format!("mesh:{}?level=1", out.display());
    let bench = last_json(&mast3r_nav(&[
        "bench", "sim", "--scene", &scene, "--frames", "2", "--json",
    ]));
    assert!(bench["triangles"].as_u64().unwrap() > 100, "{bench}");
    let refused = Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .args([
            "sim",
            "export",
            "--scene",
            &scene,
            "--out",
            tmp.path().join("again.obj").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("already a mesh"));
}
