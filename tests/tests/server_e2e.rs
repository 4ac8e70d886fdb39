//! The whole product through its API, as an operator uses it: a server with the built-in simulated
//! robot; teleop a teach route while recording; build the map; click a goal in a map frame; put the
//! robot back at the start; navigate; the robot reaches the goal (checked against the simulator's
//! ground truth, not only the server's own estimate). The WebSocket is watched along the way.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use mnav_sim::robot::RobotSpec;
use mnav_sim::route::route_planner;
use mnav_sim::teach::{LOOKAHEAD, pursue};
use mnav_tests::http;
use serde_json::{Value, json};

mod common;
use common::{SCENE, Server, wait_for};

#[test]
fn teach_by_teleop_map_click_a_goal_and_navigate_there() {
    teach_map_and_navigate("oracle", &["view", "localise_and_costmap"]);
}

/// The same with the RGB-D matcher: the map from the recorded colour and depth, navigation
/// localised from the camera's frames (no ground truth used).
#[test]
fn the_same_with_the_rgbd_matcher() {
    teach_map_and_navigate("rgbd", &["features", "localise_and_costmap"]);
}

fn teach_map_and_navigate(matcher: &str, stages: &[&str]) {
    let server = Server::start_with(&["--matcher", matcher]);
    wait_for("the simulated robot", Duration::from_secs(20), || {
        server.ok("GET", "/api/v1/robots", None)[0]["connected"] == json!(true)
    });

    // The WebSocket: hello, state, and camera frames as binary messages.
    let url = format!("ws://{}/api/v1/ws?name=e2e-watcher", server.addr);
    let (kinds, states) = server.runtime.block_on(async {
        let (mut socket, _) = tokio_tungstenite::connect_async(url.as_str()).await.unwrap();
        let (mut kinds, mut states) = (Vec::new(), 0);
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        while (states < 3 || !kinds.contains(&"camera")) && tokio::time::Instant::now() < deadline {
            let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(5), socket.next()).await else {
                break;
            };
            match m {
                tokio_tungstenite::tungstenite::Message::Text(t) => {
                    let v: Value = serde_json::from_str(&t).unwrap();
                    if v["type"] == "state" {
                        states += 1;
                        assert_eq!(v["robot"]["kind"], "simulated");
                    }
                    if v["type"] == "hello" {
                        kinds.push("hello");
                    }
                }
                tokio_tungstenite::tungstenite::Message::Binary(b) => {
                    assert_eq!(b[0], 1, "camera kind");
                    assert_eq!(
                        &b[17..19],
                        &[0xFF, 0xD8],
                        "a JPEG after kind, sequence, capture time"
                    );
                    kinds.push("camera");
                }
                _ => {}
            }
        }
        (kinds, states)
    });
    assert!(
        kinds.first() == Some(&"hello") && kinds.contains(&"camera") && states >= 3,
        "{kinds:?} {states}"
    );

    // Teach: an operator drives from the start to the next room while recording.
    let scene = SCENE.parse::<mnav_sim::SceneSource>().unwrap().build().unwrap();
    let robot = RobotSpec::default();
    let geodesics = route_planner(&scene, &robot);
    let home = server.sim_pose();
    // A spot 2.5 m away in the same room, in plain view (geodesic ≈ straight-line distance):
    // routes through doorways are the evaluation's business (`mast3r-nav eval`), not this test's.
    let target = (0..16)
        .map(|k| k as f32 * std::f32::consts::TAU / 16.0)
        .map(|a| [home.x + 2.5 * a.cos(), home.z + 2.5 * a.sin()])
        .find(|t| {
            robot.fits(&scene, *t)
                && geodesics
                    .distance(home.position(), *t)
                    .is_some_and(|d| d < 2.5 * 1.05)
        })
        .expect("a clear spot 2.5 m from the start");
    let recording = server.ok("POST", "/api/v1/recordings", Some(json!({"name": "e2e teach"})));
    let recording_id = recording["id"].as_i64().unwrap();
    assert_eq!(recording["state"], "recording");
    let route = geodesics.path(home.position(), target).expect("a route");
    let start = Instant::now();
    let mut along = 0;
    loop {
        let pose = server.sim_pose();
        let here = pose.position();
        if (here[0] - target[0]).hypot(here[1] - target[1]) < 0.3 {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "teleop did not reach {target:?}: at {pose:?}"
        );
        // From the robot to the vertex after the one it is passing (the first within 0.2 m
        // counts as passed), then the rest of the route.
        while along + 1 < route.len() && (route[along][0] - here[0]).hypot(route[along][1] - here[1]) < 0.2 {
            along += 1;
        }
        let mut path = vec![here];
        path.extend_from_slice(&route[along..]);
        let (linear, angular) = pursue(&robot, &pose, &path, LOOKAHEAD);
        // Per-step commands at the simulator's 10 Hz are velocities ×10.
        server.ok(
            "POST",
            "/api/v1/teleop",
            Some(json!({"linear": linear * 10.0, "angular": angular * 10.0})),
        );
        std::thread::sleep(Duration::from_millis(60));
    }
    let stopped = server.ok("POST", &format!("/api/v1/recordings/{recording_id}/stop"), None);
    let frames = stopped["frames"].as_u64().unwrap();
    assert!(frames >= 6, "{stopped}");
    // The simulated RGB-D camera's depth is kept beside each colour frame, losslessly.
    let recording_dir = server.app.store.recording_dir(recording_id);
    for i in 0..frames as u32 {
        let depth = mnav_bundle::read_depth_png(&recording_dir, i)
            .unwrap()
            .unwrap_or_else(|| panic!("frame {i} has its depth"));
        assert!(depth.valid_count() > depth.size().pixel_count() / 2, "frame {i}");
    }
    // A frame is stored each `record_distance` of odometry, so the stored route ends up to one
    // step (plus one camera frame of driving) short of where the robot stopped: the route length
    // is at least the distance driven less that, and never more than the route driven
    // (≤ 2.5 m plus the turn-in slack of the pursuit).
    let record_distance = server.ok("GET", "/api/v1/settings", None)["record_distance"]
        .as_f64()
        .unwrap();
    let end = server.sim_pose();
    let driven = f64::from((end.x - home.x).hypot(end.z - home.z));
    let route_length = stopped["route_length"].as_f64().unwrap();
    assert!(driven > 2.2 - 0.05, "drove {driven} m: {stopped}");
    assert!(
        route_length >= driven - record_distance - 0.1 && route_length < 3.0,
        "route length {route_length} m after driving {driven} m (frames every {record_distance} m): {stopped}"
    );

    // Map.
    let job = server.ok("POST", "/api/v1/maps", Some(json!({"recording": recording_id})));
    let job_id = job["id"].as_i64().unwrap();
    let mut map_id = 0;
    wait_for("the map build", Duration::from_secs(120), || {
        let job = server.ok("GET", &format!("/api/v1/jobs/{job_id}"), None);
        assert_ne!(job["state"], "failed", "{job}");
        map_id = job["map"].as_i64().unwrap_or(0);
        job["state"] == "done"
    });
    let map = server.ok("GET", &format!("/api/v1/maps/{map_id}"), None);
    assert_eq!(map["frames"].as_u64(), Some(frames));
    assert_eq!(map["matcher"], matcher, "{map}");
    assert!(map["nodes"].as_u64().unwrap() > 100, "{map}");

    // Goal: the floor in the middle of the last frame's lower half.
    let last = frames - 1;
    let goal = server.ok(
        "POST",
        &format!("/api/v1/maps/{map_id}/goals"),
        Some(json!({"frame": last, "x": 160, "y": 190, "name": "end of the route"})),
    );
    assert!(goal["pixels"].as_u64().unwrap() > 10, "{goal}");
    assert!(goal["reachable_nodes"].as_u64().unwrap() > 0, "{goal}");
    let goal_id = goal["id"].as_i64().unwrap();
    let mask = http(
        &server.addr,
        "GET",
        &format!("/api/v1/goals/{goal_id}/mask"),
        None,
    )
    .unwrap();
    assert_eq!(
        (mask.status, mask.header("content-type")),
        (200, Some("image/png"))
    );

    // Back to the start, then navigate.
    if let Ok(controller) = std::env::var("MNAV_E2E_CONTROLLER") {
        server.ok("PUT", "/api/v1/settings", Some(json!({"controller": controller})));
    }
    server.ok("POST", "/api/v1/sim/reset", None);
    wait_for("the robot back home", Duration::from_secs(10), || {
        let p = server.sim_pose();
        (p.x - home.x).hypot(p.z - home.z) < 0.05
    });
    let started = server.ok("POST", "/api/v1/navigation/start", Some(json!({"goal": goal_id})));
    assert_eq!(started["state"], "running", "{started}");
    // The dashboard says what localises.
    assert!(
        started["message"]
            .as_str()
            .unwrap_or("")
            .contains(&format!("({matcher} matcher)")),
        "{started}"
    );
    let mut status = Value::Null;
    wait_for("navigation to end", Duration::from_secs(240), || {
        status = server.ok("GET", "/api/v1/navigation", None);
        !matches!(status["state"].as_str(), Some("running"))
    });
    assert_eq!(status["state"], "reached", "{status}");
    assert!(status["frames"].as_u64().unwrap() > 10, "{status}");
    for &stage in stages {
        assert!(status["timings"][stage].as_f64().is_some(), "{status}");
    }
    let sim = server.ok("GET", "/api/v1/sim", None);
    let (p, g) = (&sim["pose"], &sim["goal"]);
    let distance = (p[0].as_f64().unwrap() - g[0].as_f64().unwrap())
        .hypot(p[1].as_f64().unwrap() - g[1].as_f64().unwrap());
    assert!(
        distance < 1.5,
        "ground truth: {distance:.2} m from the goal ({sim})"
    );
    let travelled =
        (p[0].as_f64().unwrap() - f64::from(home.x)).hypot(p[1].as_f64().unwrap() - f64::from(home.z));
    assert!(travelled > 1.5, "the robot moved {travelled:.2} m from the start");
}
