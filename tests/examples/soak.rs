//! A soak of `mast3r-nav serve` with the simulated robot: dashboards watching over the WebSocket
//! while an operator repeats teach → map → goal → navigate for a while, with stop-latency probes
//! along the way. Prints one JSON object (docs/reliability.md holds the figures of a 1-hour run):
//!
//! ```text
//! cargo build --release -p mast3r-nav
//! cargo run --release -p mnav-tests --example soak -- --minutes 60 --viewers 20
//! ```
//!
//! What it measures: the server's resident memory (start, after the first cycle, end, peak), every
//! HTTP status of 500 and above, recorded frames whose image cannot be read back (lost), what the
//! viewers received (state messages and camera frames per second, the oldest camera frame at
//! arrival, disconnects), and two latencies: from an operator's last teleop command to the server
//! sending zero (the watchdog) and to the robot's odometry reading zero; and from engaging the
//! e-stop to zero sent.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use clap::Parser;
use futures_util::StreamExt;
use mnav_protocol::api::BinaryKind;
use serde_json::{Value, json};

#[derive(Debug, Parser)]
struct Args {
    /// How long to run.
    #[arg(long, default_value_t = 60.0)]
    minutes: f64,
    /// Dashboards watching the whole time.
    #[arg(long, default_value_t = 20)]
    viewers: usize,
    /// The server binary (default: target/release/mast3r-nav beside this example).
    #[arg(long)]
    exe: Option<PathBuf>,
    /// The simulated scene.
    #[arg(long, default_value = "procedural:1:small")]
    scene: String,
}

/// Counters the viewers share.
#[derive(Debug, Default)]
struct Watched {
    states: AtomicU64,
    frames: AtomicU64,
    /// Milliseconds.
    oldest_frame_ms: AtomicU64,
    disconnects: AtomicU64,
}

struct Soak {
    addr: String,
    errors_5xx: u64,
    failures: Vec<String>,
}

impl Soak {
    fn call(&mut self, method: &str, path: &str, body: Option<Value>) -> (u16, Value) {
        let text = body.map(|b| b.to_string());
        match mnav_tests::http(&self.addr, method, path, text.as_deref()) {
            Ok(r) => {
                if r.status >= 500 {
                    self.errors_5xx += 1;
                    self.failures.push(format!(
                        "{method} {path}: {} {}",
                        r.status,
                        String::from_utf8_lossy(&r.body)
                    ));
                }
                let v = if r.body.is_empty() || r.header("content-type") != Some("application/json") {
                    Value::Null
                } else {
                    r.json()
                };
                (r.status, v)
            }
            Err(e) => {
                self.failures.push(format!("{method} {path}: {e}"));
                (0, Value::Null)
            }
        }
    }

    fn ok(&mut self, method: &str, path: &str, body: Option<Value>) -> Option<Value> {
        let (status, v) = self.call(method, path, body);
        if (200..300).contains(&status) {
            Some(v)
        } else {
            self.failures.push(format!("{method} {path}: {status} {v}"));
            None
        }
    }

    fn command_is_zero(&mut self) -> bool {
        let (_, c) = self.call("GET", "/api/v1/control", None);
        c["command"]["linear"] == 0.0 && c["command"]["angular"] == 0.0
    }

    fn robot_still(&mut self) -> bool {
        let (_, r) = self.call("GET", "/api/v1/robots", None);
        let v = &r[0]["odometry"]["velocity"];
        v[0].as_f64().is_some_and(|l| l.abs() < 1e-3) && v[1].as_f64().is_some_and(|a| a.abs() < 1e-3)
    }

    /// Seconds until `check` holds (polled every 5 ms, at most 2 s).
    fn time_until(&mut self, from: Instant, mut check: impl FnMut(&mut Self) -> bool) -> Option<f64> {
        while from.elapsed() < Duration::from_secs(2) {
            if check(self) {
                return Some(from.elapsed().as_secs_f64());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    fn teleop_for(&mut self, seconds: f64, angular: f64) -> Instant {
        let start = Instant::now();
        let mut last = start;
        while start.elapsed().as_secs_f64() < seconds {
            last = Instant::now();
            self.call(
                "POST",
                "/api/v1/teleop",
                Some(json!({"linear": 0.35, "angular": angular})),
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        last
    }
}

fn rss_kib(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn percentiles(values: &mut [f64]) -> Value {
    if values.is_empty() {
        return Value::Null;
    }
    values.sort_by(f64::total_cmp);
    let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize] * 1000.0;
    json!({"n": values.len(), "p50_ms": at(0.5), "p95_ms": at(0.95), "p99_ms": at(0.99), "max_ms": at(1.0)})
}

fn main() {
    let args = Args::parse();
    let exe = args.exe.clone().unwrap_or_else(|| {
        let me = std::env::current_exe().unwrap();
        me.parent().unwrap().parent().unwrap().join("mast3r-nav")
    });
    let data = tempfile::tempdir().unwrap();
    let (mut child, addr) = mnav_tests::spawn_server(
        Command::new(&exe)
            .args(mnav_tests::SERVE_ON_FREE_PORTS)
            .args(["--scene", &args.scene])
            .arg("--data")
            .arg(data.path())
            .stderr(Stdio::null()),
    );
    let pid = child.id();
    let mut soak = Soak {
        addr: addr.clone(),
        errors_5xx: 0,
        failures: Vec::new(),
    };
    let started = Instant::now();
    while soak.call("GET", "/api/v1/robots", None).1[0]["connected"] != true {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "the robot never connected"
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // The viewers.
    let watched = Arc::new(Watched::default());
    let stop = Arc::new(AtomicBool::new(false));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    for k in 0..args.viewers {
        let (addr, watched, stop) = (addr.clone(), watched.clone(), stop.clone());
        runtime.spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                let url = format!("ws://{addr}/api/v1/ws?name=viewer-{k}");
                let Ok((mut socket, _)) = tokio_tungstenite::connect_async(url.as_str()).await else {
                    watched.disconnects.fetch_add(1, Ordering::Relaxed);
                    tokio::time::sleep(Duration::from_millis(500)).await;
                    continue;
                };
                while !stop.load(Ordering::Relaxed) {
                    match tokio::time::timeout(Duration::from_secs(5), socket.next()).await {
                        Ok(Some(Ok(tokio_tungstenite::tungstenite::Message::Text(_)))) => {
                            watched.states.fetch_add(1, Ordering::Relaxed);
                        }
                        Ok(Some(Ok(tokio_tungstenite::tungstenite::Message::Binary(b)))) => {
                            if let Some((BinaryKind::Camera, _, at, _)) = BinaryKind::parse(&b) {
                                let now = std::time::SystemTime::now()
                                    .duration_since(std::time::UNIX_EPOCH)
                                    .unwrap()
                                    .as_secs_f64();
                                let age_ms = ((now - at).max(0.0) * 1000.0) as u64;
                                watched.frames.fetch_add(1, Ordering::Relaxed);
                                watched.oldest_frame_ms.fetch_max(age_ms, Ordering::Relaxed);
                            }
                        }
                        Ok(Some(Ok(_))) => {}
                        _ => {
                            watched.disconnects.fetch_add(1, Ordering::Relaxed);
                            break;
                        }
                    }
                }
            }
        });
    }
    std::thread::sleep(Duration::from_secs(2));
    let (rss_start, _) = rss_kib(pid);
    let watch_start = Instant::now();

    let deadline = Instant::now() + Duration::from_secs_f64(args.minutes * 60.0);
    let (mut stop_sent, mut stop_still, mut estop_sent) = (Vec::new(), Vec::new(), Vec::new());
    let (mut cycles, mut reached, mut frames_recorded, mut frames_lost) = (0u64, 0u64, 0u64, 0u64);
    let mut rss_after_first = 0;
    while Instant::now() < deadline {
        cycles += 1;
        soak.call("POST", "/api/v1/sim/reset", None);
        // Teach, with a stop-latency probe after each leg.
        let Some(recording) = soak.ok(
            "POST",
            "/api/v1/recordings",
            Some(json!({"name": format!("soak {cycles}")})),
        ) else {
            std::thread::sleep(Duration::from_secs(1));
            continue;
        };
        let recording = recording["id"].as_i64().unwrap_or(0);
        for leg in 0..4 {
            let last = soak.teleop_for(2.5, if leg % 2 == 0 { 0.5 } else { -0.4 });
            if let Some(t) = soak.time_until(last, Soak::command_is_zero) {
                stop_sent.push(t);
            }
            if let Some(t) = soak.time_until(last, Soak::robot_still) {
                stop_still.push(t);
            }
        }
        soak.ok("POST", &format!("/api/v1/recordings/{recording}/stop"), None);
        let frames = soak
            .ok("GET", &format!("/api/v1/recordings/{recording}/frames"), None)
            .and_then(|f| f.as_array().map(Vec::len))
            .unwrap_or(0);
        frames_recorded += frames as u64;
        for i in 0..frames {
            let image = mnav_tests::http(
                &addr,
                "GET",
                &format!("/api/v1/recordings/{recording}/frames/{i}/image"),
                None,
            );
            if !image.is_ok_and(|r| r.status == 200 && r.body.starts_with(b"\x89PNG")) {
                frames_lost += 1;
            }
        }
        // Map, goal, navigation.
        if frames >= 2
            && let Some(job) = soak.ok("POST", "/api/v1/maps", Some(json!({"recording": recording})))
        {
            let job = job["id"].as_i64().unwrap_or(0);
            let mut map = None;
            let t = Instant::now();
            while t.elapsed() < Duration::from_secs(300) {
                let (_, j) = soak.call("GET", &format!("/api/v1/jobs/{job}"), None);
                match j["state"].as_str() {
                    Some("done") => {
                        map = j["map"].as_i64();
                        break;
                    }
                    Some("failed" | "cancelled") => {
                        soak.failures.push(format!("map job {job}: {j}"));
                        break;
                    }
                    _ => std::thread::sleep(Duration::from_millis(200)),
                }
            }
            if let Some(map) = map {
                let info = soak
                    .ok("GET", &format!("/api/v1/maps/{map}"), None)
                    .unwrap_or_default();
                let (last, w, h) = (
                    info["frames"].as_u64().unwrap_or(1).saturating_sub(1),
                    info["camera"]["width"].as_u64().unwrap_or(320),
                    info["camera"]["height"].as_u64().unwrap_or(240),
                );
                let goal = soak.ok(
                    "POST",
                    &format!("/api/v1/maps/{map}/goals"),
                    Some(json!({"frame": last, "x": w / 2, "y": h * 2 / 3})),
                );
                if let Some(goal) = goal {
                    soak.call("POST", "/api/v1/sim/reset", None);
                    if soak
                        .ok(
                            "POST",
                            "/api/v1/navigation/start",
                            Some(json!({"goal": goal["id"]})),
                        )
                        .is_some()
                    {
                        let t = Instant::now();
                        while t.elapsed() < Duration::from_secs(90) {
                            let (_, n) = soak.call("GET", "/api/v1/navigation", None);
                            match n["state"].as_str() {
                                Some("reached") => {
                                    reached += 1;
                                    break;
                                }
                                Some("failed" | "stopped" | "idle") => break,
                                _ => std::thread::sleep(Duration::from_millis(250)),
                            }
                        }
                        soak.call("POST", "/api/v1/navigation/stop", None);
                    }
                }
                soak.call("DELETE", &format!("/api/v1/maps/{map}"), None);
            }
        }
        // The e-stop while driving.
        soak.teleop_for(1.0, 0.0);
        let engaged = Instant::now();
        soak.ok("POST", "/api/v1/estop", Some(json!({"engaged": true})));
        if let Some(t) = soak.time_until(engaged, Soak::command_is_zero) {
            estop_sent.push(t);
        }
        soak.ok("POST", "/api/v1/estop", Some(json!({"engaged": false})));
        soak.call("DELETE", &format!("/api/v1/recordings/{recording}"), None);
        if cycles == 1 {
            rss_after_first = rss_kib(pid).0;
        }
        eprintln!(
            "cycle {cycles}: {:.0} s, rss {} MiB, {} failures",
            started.elapsed().as_secs_f64(),
            rss_kib(pid).0 / 1024,
            soak.failures.len()
        );
    }
    let watched_seconds = watch_start.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    let (rss_end, rss_peak) = rss_kib(pid);
    let alive = child.try_wait().unwrap().is_none();
    let viewers = args.viewers.max(1) as f64;
    let report = json!({
        "minutes": started.elapsed().as_secs_f64() / 60.0,
        "viewers": args.viewers,
        "cycles": cycles,
        "navigations_reached": reached,
        "server_alive": alive,
        "memory_mib": {
            "start": rss_start as f64 / 1024.0,
            "after_first_cycle": rss_after_first as f64 / 1024.0,
            "end": rss_end as f64 / 1024.0,
            "peak": rss_peak as f64 / 1024.0,
        },
        "http_5xx": soak.errors_5xx,
        "frames_recorded": frames_recorded,
        "frames_lost": frames_lost,
        "viewer": {
            "states_per_second": watched.states.load(Ordering::Relaxed) as f64 / viewers / watched_seconds,
            "camera_frames_per_second": watched.frames.load(Ordering::Relaxed) as f64 / viewers / watched_seconds,
            "oldest_camera_frame_ms": watched.oldest_frame_ms.load(Ordering::Relaxed),
            "disconnects": watched.disconnects.load(Ordering::Relaxed),
        },
        "stop_latency": {
            "zero_sent_after_last_teleop": percentiles(&mut stop_sent),
            "robot_still_after_last_teleop": percentiles(&mut stop_still),
            "zero_sent_after_estop": percentiles(&mut estop_sent),
        },
        "failures": soak.failures.iter().take(20).collect::<Vec<_>>(),
        "failure_count": soak.failures.len(),
    });
    println!("{report}");
    runtime.shutdown_timeout(Duration::from_secs(2));
    let _ = Command::new("kill").args(["-TERM", &pid.to_string()]).status();
    let _ = child.wait();
}
