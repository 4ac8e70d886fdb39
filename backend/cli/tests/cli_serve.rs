//! `mast3r-nav serve` as a process: `kill -9` in the middle of a recording loses at most the frame
//! in flight, and a restarted server finds every recording, map and goal; a robot that is not the
//! built-in simulator (a `sim-robot` process over zenoh) is mapped and localised with MASt3R.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::Serve;

use mnav_tests::http;
use serde_json::json;

#[test]
fn kill_9_mid_recording_keeps_the_frames_and_a_restart_finds_everything() {
    let data = tempfile::tempdir().unwrap();
    let server = Serve::start(data.path());
    server.wait_for("the robot", |s| {
        s.ok("GET", "/api/v1/robots", None)[0]["connected"] == json!(true)
    });
    let recording = server.ok("POST", "/api/v1/recordings", Some(json!({"name": "crash test"})));
    let id = recording["id"].as_i64().unwrap();
    // Turn in place: a frame every 15 degrees.
    let mut before = 0;
    let start = Instant::now();
    while before < 8 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "only {before} frames recorded"
        );
        server.ok(
            "POST",
            "/api/v1/teleop",
            Some(json!({"linear": 0.0, "angular": 1.0})),
        );
        std::thread::sleep(Duration::from_millis(60));
        before = server.ok("GET", &format!("/api/v1/recordings/{id}"), None)["frames"]
            .as_u64()
            .unwrap();
    }
    let mut server = server;
    server.child.kill().unwrap(); // SIGKILL
    server.child.wait().unwrap();
    drop(server);

    let server = Serve::start(data.path());
    let row = server.ok("GET", &format!("/api/v1/recordings/{id}"), None);
    assert_eq!(row["state"], "interrupted", "{row}");
    let after = row["frames"].as_u64().unwrap();
    assert!(
        after >= before,
        "{before} frames counted before the kill, {after} after"
    );
    let frames = server.ok("GET", &format!("/api/v1/recordings/{id}/frames"), None);
    let frames = frames.as_array().unwrap();
    assert_eq!(frames.len() as u64, after);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(
            f["index"].as_u64(),
            Some(i as u64),
            "frames are numbered without gaps"
        );
        let image = http(
            &server.addr,
            "GET",
            &format!("/api/v1/recordings/{id}/frames/{i}/image"),
            None,
        )
        .unwrap();
        assert_eq!(image.status, 200);
        assert_eq!(&image.body[..8], b"\x89PNG\r\n\x1a\n", "frame {i} is a whole PNG");
    }

    // A map and a goal from the interrupted recording survive another restart.
    let job = server.ok("POST", "/api/v1/maps", Some(json!({"recording": id})));
    let job_id = job["id"].as_i64().unwrap();
    let mut map = 0;
    server.wait_for("the map", |s| {
        let job = s.ok("GET", &format!("/api/v1/jobs/{job_id}"), None);
        assert_ne!(job["state"], "failed", "{job}");
        map = job["map"].as_i64().unwrap_or(0);
        job["state"] == "done"
    });
    let goal = server.ok(
        "POST",
        &format!("/api/v1/maps/{map}/goals"),
        Some(json!({"frame": 0, "x": 160, "y": 200})),
    );
    drop(server);

    let server = Serve::start(data.path());
    let maps = server.ok("GET", "/api/v1/maps", None);
    assert_eq!(maps.as_array().unwrap().len(), 1, "{maps}");
    assert_eq!(maps[0]["id"].as_i64(), Some(map));
    let goals = server.ok("GET", &format!("/api/v1/maps/{map}/goals"), None);
    assert_eq!(goals[0]["id"], goal["id"], "{goals}");
    let recordings = server.ok("GET", "/api/v1/recordings", None);
    assert_eq!(recordings.as_array().unwrap().len(), 1);
}

fn fixtures() -> Option<std::path::PathBuf> {
    let dir =
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/mast3r-tiny");
    if dir.join("model.safetensors").exists() {
        Some(dir)
    } else {
        eprintln!("skipped: the MASt3R fixtures are not beside the repository");
        None
    }
}

#[test]
fn a_zenoh_robot_is_mapped_and_localised_with_mast3r() {
    let Some(fixtures) = fixtures() else { return };
    // The network on the CPU, and on wgpu's software adapter (the GPU kernels).
    for device in ["cpu", "wgpu:software"] {
        mapped_and_localised_on(&fixtures, device);
    }
}

fn mapped_and_localised_on(fixtures: &std::path::Path, device: &str) {
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let _robot = common::sim_robot(&endpoint, &[]);
    let data = tempfile::tempdir().unwrap();
    let weights = fixtures.join("model.safetensors");
    let config = fixtures.join("config.json");
    let server = Serve::start_with(
        data.path(),
        &[
            "--robot",
            "zenoh",
            "--connect",
            &endpoint,
            "--mast3r-weights",
            weights.to_str().unwrap(),
            "--mast3r-config",
            config.to_str().unwrap(),
            "--mast3r-size",
            "64",
            "--mast3r-device",
            device,
        ],
    );
    server.wait_for("the robot over zenoh", |s| {
        s.ok("GET", "/api/v1/robots", None)[0]["connected"] == json!(true)
    });
    let robot = server.ok("GET", "/api/v1/robots", None);
    assert_eq!(robot[0]["kind"], "zenoh", "{robot}");
    let sim = http(&server.addr, "GET", "/api/v1/sim", None).unwrap();
    assert_eq!(sim.status, 404, "no ground truth for a zenoh robot");

    let recording = server.ok("POST", "/api/v1/recordings", None);
    let id = recording["id"].as_i64().unwrap();
    assert_eq!(recording["simulated"], false);
    let start = Instant::now();
    loop {
        let frames = server.ok("GET", &format!("/api/v1/recordings/{id}"), None)["frames"]
            .as_u64()
            .unwrap();
        if frames >= 5 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "only {frames} frames");
        server.ok(
            "POST",
            "/api/v1/teleop",
            Some(json!({"linear": 0.0, "angular": 1.0})),
        );
        std::thread::sleep(Duration::from_millis(60));
    }
    server.ok("POST", &format!("/api/v1/recordings/{id}/stop"), None);
    // The robot's camera sends depth too (the RGB-D matcher, the default, would take it): MASt3R
    // is asked for by name.
    let job = server.ok(
        "POST",
        "/api/v1/maps",
        Some(json!({"recording": id, "matcher": "mast3r"})),
    );
    let job_id = job["id"].as_i64().unwrap();
    let mut map = 0;
    server.wait_for("the MASt3R map", |s| {
        let job = s.ok("GET", &format!("/api/v1/jobs/{job_id}"), None);
        assert_ne!(job["state"], "failed", "{job}");
        map = job["map"].as_i64().unwrap_or(0);
        job["state"] == "done"
    });
    let info = server.ok("GET", &format!("/api/v1/maps/{map}"), None);
    assert_eq!(info["matcher"], "mast3r", "{info}");
    assert_eq!(
        (
            info["camera"]["width"].as_u64(),
            info["camera"]["height"].as_u64()
        ),
        (Some(64), Some(48)),
        "model-size frames"
    );
    assert!(info["nodes"].as_u64().unwrap() > 0, "{info}");
    // Each frame's encoding is stored with the map (f16), for the localiser to read.
    let encodings = data
        .path()
        .join("maps")
        .join(format!("job-{job_id}"))
        .join("encodings");
    let stored = std::fs::read_dir(&encodings).map_or(0, |d| d.count());
    assert_eq!(
        Some(stored as u64),
        info["frames"].as_u64(),
        "{}",
        encodings.display()
    );
    let frame = http(
        &server.addr,
        "GET",
        &format!("/api/v1/maps/{map}/frames/0/image"),
        None,
    )
    .unwrap();
    assert_eq!(frame.status, 200);
    let goal = server.ok(
        "POST",
        &format!("/api/v1/maps/{map}/goals"),
        Some(json!({"frame": 0, "x": 32, "y": 30})),
    );
    assert_eq!(goal["region"], "disc", "{goal}");
    let goal_id = goal["id"].as_i64().unwrap();
    if goal["reachable_nodes"].as_u64().unwrap() == 0 {
        // Random weights may leave the goal's frame unmatched; navigation must then refuse clearly.
        let refused = http(
            &server.addr,
            "POST",
            "/api/v1/navigation/start",
            Some(&json!({"goal": goal_id}).to_string()),
        )
        .unwrap();
        assert_eq!(refused.status, 409);
        return;
    }
    let started = server.ok("POST", "/api/v1/navigation/start", Some(json!({"goal": goal_id})));
    assert_eq!(started["state"], "running", "{started}");
    server.wait_for("localised frames", |s| {
        let status = s.ok("GET", "/api/v1/navigation", None);
        assert_ne!(status["state"], "failed", "{status}");
        status["frames"].as_u64().unwrap_or(0) >= 3 || status["state"] == "reached"
    });
    let status = server.ok("GET", "/api/v1/navigation", None);
    assert!(
        status["timings"]["localise_and_costmap"].as_f64().is_some(),
        "{status}"
    );
    let stopped = server.ok("POST", "/api/v1/navigation/stop", None);
    assert!(
        matches!(stopped["state"].as_str(), Some("stopped" | "reached")),
        "{stopped}"
    );
}

#[test]
fn the_bare_command_serves_the_dashboard_with_a_simulated_robot() {
    let data = tempfile::tempdir().unwrap();
    // The defaults, with the ports and the data folder moved out of the way through the environment.
    let server = Serve::spawn(
        Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
            .env("MNAV_PORT", "0")
            .env("MNAV_ZENOH_PORT", "0")
            .env("MNAV_DATA", data.path()),
    );
    assert!(
        server.addr.starts_with("127.0.0.1:"),
        "loopback by default: {}",
        server.addr
    );
    let page = http(&server.addr, "GET", "/", None).unwrap();
    assert_eq!(page.status, 200);
    assert!(String::from_utf8_lossy(&page.body).contains("<title>MASt3R-Nav</title>"));
    let view = http(&server.addr, "GET", "/maps", None).unwrap();
    assert_eq!(view.status, 200, "client-side views get the page");
    server.wait_for("the simulated robot", |s| {
        let robots = s.ok("GET", "/api/v1/robots", None);
        robots[0]["kind"] == "simulated" && robots[0]["connected"] == json!(true)
    });
    let health = server.ok("GET", "/api/v1/health", None);
    assert_eq!(health["token_required"], false);
}
