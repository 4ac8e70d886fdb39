//! The server as operators and attackers meet it, as processes on loopback: two default servers on
//! one host keep their robots apart; no zenoh peer drives the built-in robot; concurrent goal clicks
//! get their own ids and masks; SIGTERM stops a recording as Ctrl-C does; slow and idle HTTP
//! clients are cut off and past the connection cap a client gets a clear 503; a seeded fuzz of
//! every documented operation, the WebSocket and the zenoh decoders gives no 5xx and no panic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{Serve, free_port};
use mnav_tests::{http, http_with};
use serde_json::{Value, json};

const EXE: &str = env!("CARGO_BIN_EXE_mast3r-nav");

/// `mast3r-nav serve` on the zenoh rendezvous port `zenoh_port` (shared by servers that would meet
/// there with default flags), with a data folder of its own.
fn serve_on_rendezvous(data: &std::path::Path, zenoh_port: u16, extra: &[&str]) -> Serve {
    Serve::spawn(
        Command::new(EXE)
            .args(["serve", "--port", "0", "--compute", "cpu", "--data"])
            .arg(data)
            .args(["--zenoh-port", &zenoh_port.to_string()])
            .args(extra),
    )
}

fn connected(s: &Serve) -> bool {
    s.ok("GET", "/api/v1/robots", None)[0]["connected"] == json!(true)
}

fn topic<'a>(robot: &'a Value, name: &str) -> &'a Value {
    robot["topics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["topic"].as_str().is_some_and(|n| n.ends_with(name)))
        .unwrap_or_else(|| panic!("no topic {name} in {robot}"))
}

fn sim_position(s: &Serve) -> [f64; 2] {
    let p = &s.ok("GET", "/api/v1/sim", None)["pose"];
    [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()]
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Turns in place (a frame every 15 degrees) until the recording has `frames` frames.
fn record_turning(s: &Serve, id: i64, frames: u64) {
    s.turn_until(Duration::from_secs(60), |s| {
        let n = s.ok("GET", &format!("/api/v1/recordings/{id}"), None)["frames"]
            .as_u64()
            .unwrap();
        if n >= frames {
            Ok(())
        } else {
            Err(format!("only {n} frames"))
        }
    });
}

#[test]
fn two_default_servers_on_one_host_keep_their_robots_apart() {
    let rendezvous = free_port();
    let (da, db) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let a = serve_on_rendezvous(da.path(), rendezvous, &[]);
    let b = serve_on_rendezvous(db.path(), rendezvous, &["--scene", "procedural:2:small"]);
    a.wait_for("robot A", connected);
    b.wait_for("robot B", connected);
    // Odometry at the simulator's 10 Hz, from one publisher, on each.
    let before = a.ok("GET", "/api/v1/robots", None)[0].clone();
    std::thread::sleep(Duration::from_secs(2));
    let after = a.ok("GET", "/api/v1/robots", None)[0].clone();
    let rate = (topic(&after, "odom")["messages"].as_u64().unwrap()
        - topic(&before, "odom")["messages"].as_u64().unwrap()) as f64
        / 2.0;
    assert!(
        rate < 13.0,
        "odometry at {rate} Hz: another robot's messages arrive"
    );
    for robot in [after, b.ok("GET", "/api/v1/robots", None)[0].clone()] {
        // One publisher on every topic the robot sends; none on the optional one it does not
        // (aligned depth).
        for t in robot["topics"].as_array().unwrap() {
            let heard = t["messages"].as_u64().unwrap() > 0;
            assert_eq!(t["publishers"], u64::from(heard), "{robot}");
            assert!(heard || t["required"] == false, "{robot}");
        }
        assert_eq!(robot["warnings"], json!([]), "{robot}");
    }
    // A drive recorded on A is A's drive alone.
    let start = sim_position(&a);
    let recording = a.ok("POST", "/api/v1/recordings", None);
    let id = recording["id"].as_i64().unwrap();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        a.ok(
            "POST",
            "/api/v1/teleop",
            Some(json!({"linear": 0.4, "angular": 0.3})),
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let stopped = a.ok("POST", &format!("/api/v1/recordings/{id}/stop"), None);
    let driven = distance(start, sim_position(&a));
    let route = stopped["route_length"].as_f64().unwrap();
    assert!(
        route <= driven * 1.5 + 0.3,
        "recorded {route:.2} m of route for a {driven:.2} m drive: {stopped}"
    );
    drop((a, b));

    // Exposed robots meet on the rendezvous: each server sees two publishers, says so, and refuses
    // to record.
    let rendezvous = free_port();
    let (dc, dd) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let c = serve_on_rendezvous(dc.path(), rendezvous, &["--expose-sim"]);
    let d = serve_on_rendezvous(dd.path(), rendezvous, &["--expose-sim"]);
    c.wait_for("two publishers seen", |s| {
        let robot = s.ok("GET", "/api/v1/robots", None)[0].clone();
        topic(&robot, "odom")["publishers"] == 2
    });
    let robot = c.ok("GET", "/api/v1/robots", None)[0].clone();
    let warnings = robot["warnings"].to_string();
    assert!(warnings.contains("more than one robot"), "{robot}");
    let refused = http(&c.addr, "POST", "/api/v1/recordings", Some("{}")).unwrap();
    assert_eq!(refused.status, 409, "{}", String::from_utf8_lossy(&refused.body));
    assert!(refused.json()["reason"].as_str().unwrap().contains("publish"));
    let control = c.ok("GET", "/api/v1/control", None);
    assert_eq!(
        control["lease_holder"],
        Value::Null,
        "a refused start took the lease: {control}"
    );
    drop(d);
}

#[test]
fn no_zenoh_peer_drives_the_built_in_robot() {
    let rendezvous = free_port();
    let data = tempfile::tempdir().unwrap();
    let server = serve_on_rendezvous(data.path(), rendezvous, &[]);
    server.wait_for("the robot", connected);
    server.ok("POST", "/api/v1/estop", Some(json!({"engaged": true})));
    let before = sim_position(&server);
    // A peer on the rendezvous publishing cmd_vel at 100 Hz, as the issue's attacker did.
    let drive = |seconds: &str| {
        let status = Command::new(EXE)
            .args([
                "robot", "drive", "--linear", "0.5", "--for", seconds, "--rate", "100",
            ])
            .args([
                "--wait",
                "1s",
                "--no-stop",
                "--zenoh-port",
                &rendezvous.to_string(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success());
        std::thread::sleep(Duration::from_millis(300));
    };
    drive("2s");
    let moved = distance(before, sim_position(&server));
    assert!(
        moved < 1e-3,
        "a zenoh peer moved the e-stopped robot {moved:.3} m"
    );
    // Not even without the e-stop: the simulated robot takes commands from its server only.
    let released = http(
        &server.addr,
        "POST",
        "/api/v1/estop",
        Some(r#"{"engaged":false}"#),
    )
    .unwrap();
    assert_eq!(released.status, 200);
    drive("1s");
    let moved = distance(before, sim_position(&server));
    assert!(moved < 1e-3, "a zenoh peer moved the private robot {moved:.3} m");
}

#[test]
fn sigterm_during_a_recording_leaves_it_stopped() {
    let data = tempfile::tempdir().unwrap();
    let mut server = Serve::start(data.path());
    server.wait_for("the robot", connected);
    let id = server.ok("POST", "/api/v1/recordings", None)["id"]
        .as_i64()
        .unwrap();
    record_turning(&server, id, 3);
    let pid = server.child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let start = Instant::now();
    let status = loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "still running after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit after SIGTERM: {status}");
    drop(server);
    let server = Serve::start(data.path());
    let row = server.ok("GET", &format!("/api/v1/recordings/{id}"), None);
    assert_eq!(row["state"], "stopped", "{row}");
}

/// A map of a short turning recording.
fn small_map(server: &Serve) -> i64 {
    let id = server.ok("POST", "/api/v1/recordings", None)["id"]
        .as_i64()
        .unwrap();
    record_turning(server, id, 6);
    server.ok("POST", &format!("/api/v1/recordings/{id}/stop"), None);
    let job = server.ok("POST", "/api/v1/maps", Some(json!({"recording": id})));
    let job = job["id"].as_i64().unwrap();
    let mut map = 0;
    server.wait_for("the map", |s| {
        let job = s.ok("GET", &format!("/api/v1/jobs/{job}"), None);
        assert_ne!(job["state"], "failed", "{job}");
        map = job["map"].as_i64().unwrap_or(0);
        job["state"] == "done"
    });
    map
}

#[test]
fn concurrent_goal_clicks_get_their_own_ids_and_masks() {
    let data = tempfile::tempdir().unwrap();
    let server = Serve::start(data.path());
    server.wait_for("the robot", connected);
    let map = small_map(&server);
    let info = server.ok("GET", &format!("/api/v1/maps/{map}"), None);
    let (w, h) = (
        info["camera"]["width"].as_u64().unwrap() as u32,
        info["camera"]["height"].as_u64().unwrap() as u32,
    );
    let mut ids = std::collections::BTreeSet::new();
    for round in 0..15u32 {
        let clicks: Vec<[u32; 3]> = (0..4u32)
            .map(|k| {
                [
                    k % 3,
                    (w / 5) * (k + 1) + round % 7,
                    h / 2 + 20 + (round * 5) % 40,
                ]
            })
            .collect();
        let replies: Vec<(u16, Value)> = std::thread::scope(|scope| {
            let handles: Vec<_> = clicks
                .iter()
                .map(|[frame, x, y]| {
                    let addr = server.addr.clone();
                    let body = json!({"frame": frame, "x": x, "y": y}).to_string();
                    scope.spawn(move || {
                        let r =
                            http(&addr, "POST", &format!("/api/v1/maps/{map}/goals"), Some(&body)).unwrap();
                        (r.status, r.json())
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for ((status, goal), [frame, x, y]) in replies.iter().zip(&clicks) {
            assert_eq!(*status, 201, "round {round}: {goal}");
            assert_eq!(goal["click"], json!([x, y]), "{goal}");
            assert_eq!(goal["frame"], *frame);
            let id = goal["id"].as_i64().unwrap();
            assert!(ids.insert(id), "id {id} given twice");
            let mask = http(&server.addr, "GET", &format!("/api/v1/goals/{id}/mask"), None).unwrap();
            assert_eq!(mask.status, 200);
            let mask = image::load_from_memory(&mask.body).unwrap().to_rgba8();
            assert_eq!(
                mask.get_pixel(*x, *y).0[3],
                255,
                "goal {id}'s mask does not hold its own click ({x}, {y})"
            );
        }
    }
    let stored = server.ok("GET", &format!("/api/v1/maps/{map}/goals"), None);
    assert_eq!(stored.as_array().unwrap().len(), 60);
}

/// Whether the server closed `stream` (EOF or reset) within `within`, reading whatever it sent.
fn closed_within(stream: &mut TcpStream, within: Duration) -> (bool, Vec<u8>) {
    stream.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let start = Instant::now();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    while start.elapsed() < within {
        match stream.read(&mut buf) {
            Ok(0) => return (true, got),
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return (true, got),
        }
    }
    (false, got)
}

#[test]
fn slow_and_idle_http_clients_are_cut_off_and_the_connection_cap_answers_503() {
    let data = tempfile::tempdir().unwrap();
    let server = Serve::start_with(
        data.path(),
        &[
            "--header-timeout",
            "1",
            "--body-timeout",
            "1",
            "--idle-timeout",
            "2",
            "--max-connections",
            "24",
        ],
    );
    // Idle sockets up to the cap; the next connection is told why it is refused.
    let mut idle: Vec<TcpStream> = (0..24)
        .map(|_| TcpStream::connect(&server.addr).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    let refused = http(&server.addr, "GET", "/api/v1/health", None).unwrap();
    assert_eq!(refused.status, 503);
    assert_eq!(refused.json()["error"], "unavailable");
    // They are all closed by the timeouts, and the server answers again.
    let start = Instant::now();
    for s in &mut idle {
        let left = Duration::from_secs(6).saturating_sub(start.elapsed());
        assert!(closed_within(s, left).0, "an idle connection stayed open");
    }
    assert!(start.elapsed() < Duration::from_secs(6));
    assert_eq!(
        http(&server.addr, "GET", "/api/v1/health", None).unwrap().status,
        200
    );

    // Headers that never end.
    let mut partial = TcpStream::connect(&server.addr).unwrap();
    partial
        .write_all(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        .unwrap();
    assert!(
        closed_within(&mut partial, Duration::from_secs(4)).0,
        "partial headers held"
    );
    // A body that never ends: a 408 with the usual error body.
    let mut slow_body = TcpStream::connect(&server.addr).unwrap();
    slow_body
        .write_all(
            b"POST /api/v1/teleop HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"linear\"",
        )
        .unwrap();
    let (closed, reply) = closed_within(&mut slow_body, Duration::from_secs(5));
    let text = String::from_utf8_lossy(&reply);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("\"error\":\"timeout\""), "{text}");
    assert!(closed, "the slow body's connection stayed open");
    // A keep-alive connection left idle after a request.
    let mut kept = TcpStream::connect(&server.addr).unwrap();
    kept.write_all(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let (closed, reply) = closed_within(&mut kept, Duration::from_secs(5));
    assert!(String::from_utf8_lossy(&reply).starts_with("HTTP/1.1 200"));
    assert!(closed, "an idle keep-alive connection stayed open");
}

/// A small deterministic generator (xorshift64*), so a failing fuzz run can be replayed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

fn fuzz_value(rng: &mut Rng, depth: u32) -> Value {
    match rng.below(if depth > 2 { 6 } else { 9 }) {
        0 => Value::Null,
        1 => json!(rng.below(2) == 0),
        2 => json!(rng.below(20) as i64 - 5),
        3 => json!(*rng.pick(&[0.1, -3.5, 1e308, -1e-9, 0.0, 42.0])),
        4 => json!(*rng.pick(&["", "x", "💥", "../../etc/passwd", "a\u{0}b", "pixelreact"])),
        5 => json!(u64::MAX),
        6 => Value::Array((0..rng.below(4)).map(|_| fuzz_value(rng, depth + 1)).collect()),
        _ => fuzz_object(rng, depth + 1),
    }
}

const FIELDS: &[&str] = &[
    "linear",
    "angular",
    "engaged",
    "name",
    "recording",
    "intra",
    "subsample",
    "frame",
    "x",
    "y",
    "goal",
    "pose",
    "max_linear",
    "max_angular",
    "record_distance",
    "record_angle_degrees",
    "goal_tolerance",
    "controller",
    "lease_timeout_seconds",
    "type",
    "grant",
    "junk",
];

fn fuzz_object(rng: &mut Rng, depth: u32) -> Value {
    let mut map = serde_json::Map::new();
    for _ in 0..rng.below(5) {
        map.insert(rng.pick(FIELDS).to_string(), fuzz_value(rng, depth));
    }
    Value::Object(map)
}

/// Query strings the fuzz adds: bad numbers, bad percent-encoding, repeats.
const QUERIES: &[&str] = &["?map=1", "?map=x", "?token=%zz", "?a=1&a=2", "?name=%F0%9F"];

/// Raw bodies that are not JSON objects, or not JSON at all.
const RAW_BODIES: &[&str] = &[
    "",
    "{",
    "[]",
    "null",
    "\"x\"",
    "{\"a\":",
    "\u{feff}{}",
    "{}{}",
    "nan",
];

#[test]
fn a_seeded_fuzz_of_every_operation_the_websocket_and_zenoh_gives_no_5xx_and_no_panic() {
    let data = tempfile::tempdir().unwrap();
    let mut server = Serve::spawn(
        Command::new(EXE)
            .args(mnav_tests::SERVE_ON_FREE_PORTS)
            .arg("--data")
            .arg(data.path())
            .stderr(Stdio::piped()),
    );
    let stderr = server.child.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = std::io::BufReader::new(stderr).read_to_string(&mut text);
        text
    });
    server.wait_for("the robot", connected);
    let doc = server.ok("GET", "/api/v1/openapi.json", None);
    let mut operations = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            operations.push((method.to_uppercase(), path.clone()));
        }
    }
    assert!(operations.len() > 30, "{operations:?}");
    let ids = [
        "1",
        "0",
        "999999",
        "-1",
        "+1",
        "01",
        "x",
        "%00",
        "1e3",
        "18446744073709551616",
        "",
    ];
    let mut rng = Rng(0x5eed_2026_1218);
    let mut statuses = std::collections::BTreeMap::<u16, u32>::new();
    let requests = 2_400;
    for n in 0..requests {
        let (method, path) = rng.pick(&operations).clone();
        let method = if rng.below(20) == 0 {
            rng.pick(&["PATCH", "DELETE", "PUT", "OPTIONS"]).to_string()
        } else {
            method
        };
        let filled: String = path
            .split('/')
            .map(|seg| {
                if seg.starts_with('{') {
                    rng.pick(&ids).to_string()
                } else {
                    seg.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("/");
        let mut uri = format!("/api/v1{filled}");
        if rng.below(4) == 0 {
            let query = *rng.pick(QUERIES);
            uri.push_str(query);
        }
        let body = match rng.below(4) {
            0 => None,
            1 => Some(rng.pick(RAW_BODIES).to_string()),
            _ => Some(fuzz_object(&mut rng, 0).to_string()),
        };
        let client = rng
            .pick(&["", "api", "bad id!", "0123456789abcdef0123456789abcdef"])
            .to_string();
        let mut headers: Vec<(&str, &str)> = Vec::new();
        if !client.is_empty() {
            headers.push(("X-Client-Id", client.as_str()));
        }
        if rng.below(10) == 0 {
            headers.push(("Content-Type", "text/plain"));
        }
        let path_for_ws = uri.contains("/ws") || uri.contains("/meshcat");
        let reply = http_with(&server.addr, &method, &uri, body.as_deref(), &headers)
            .unwrap_or_else(|e| panic!("request {n} {method} {uri}: {e}"));
        *statuses.entry(reply.status).or_default() += 1;
        assert!(
            reply.status < 500 || (reply.status == 507 || reply.status == 503 && path_for_ws),
            "request {n}: {method} {uri} {body:?} → {} {}",
            reply.status,
            String::from_utf8_lossy(&reply.body)
        );
        if reply.status >= 400 {
            let e = reply.json();
            assert!(
                e["error"].is_string() && e["reason"].is_string(),
                "{method} {uri}: {e}"
            );
        }
        // Whatever it did, leave the robot free for the next requests.
        if n % 200 == 0 {
            let _ = http(&server.addr, "POST", "/api/v1/navigation/stop", None);
        }
    }
    eprintln!("fuzz: {requests} requests, statuses {statuses:?}");

    // The WebSocket: messages of every kind and none, text and binary.
    let url = format!("ws://{}/api/v1/ws?name=fuzzer", server.addr);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        use futures_util::{SinkExt, StreamExt};
        use tokio_tungstenite::tungstenite::Message;
        let (mut socket, _) = tokio_tungstenite::connect_async(url.as_str()).await.unwrap();
        for _ in 0..400 {
            let message = match rng.below(4) {
                0 => Message::Binary(vec![rng.below(256) as u8; rng.below(64)].into()),
                1 => Message::Text(rng.pick(RAW_BODIES).to_string().into()),
                _ => {
                    let mut v = fuzz_object(&mut rng, 0);
                    v["type"] = json!(*rng.pick(&[
                        "teleop", "estop", "acquire", "release", "request", "answer", "fly"
                    ]));
                    Message::Text(v.to_string().into())
                }
            };
            socket.send(message).await.unwrap();
        }
        // Still served: a state message arrives after all that.
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        loop {
            assert!(tokio::time::Instant::now() < deadline, "no state after the fuzz");
            let m = tokio::time::timeout(Duration::from_secs(5), socket.next())
                .await
                .unwrap()
                .unwrap()
                .unwrap();
            if let Message::Text(t) = m
                && t.contains("\"type\":\"state\"")
            {
                break;
            }
        }
        // Bad upgrades get the usual error body.
        for query in ["client=someone", "name=", "name=%00", "x=1"] {
            let url = format!("ws://{}/api/v1/ws?{query}", server.addr);
            match tokio_tungstenite::connect_async(url.as_str()).await {
                Err(tokio_tungstenite::tungstenite::Error::Http(r)) => {
                    assert_eq!(r.status(), 400, "{query}");
                    let body: Value = serde_json::from_slice(r.body().as_deref().unwrap()).unwrap();
                    assert_eq!(body["error"], "bad_request", "{query}: {body}");
                }
                other => panic!("{query}: {other:?}"),
            }
        }
    });
    let health = server.ok("GET", "/api/v1/health", None);
    assert_eq!(health["status"], "ok");
    assert!(server.child.try_wait().unwrap().is_none(), "the server died");
    let pid = server.child.id().to_string();
    Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    server.child.wait().unwrap();
    let log = log.join().unwrap();
    assert!(!log.contains("panicked"), "the server panicked:\n{log}");
}

/// A PNG header that says `width`×`height` (nothing after it decodes): enough for a decoder to ask
/// for the memory.
fn png_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &[0u8; 3],
        1,
        1,
        image::ExtendedColorType::Rgb8,
    )
    .unwrap();
    // Signature (8), IHDR length and type (8), then width and height; the chunk's CRC follows its 13
    // data bytes.
    png[16..20].copy_from_slice(&width.to_be_bytes());
    png[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32fast::hash(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    png
}

#[test]
fn robot_topics_fuzzed_over_zenoh_give_warnings_not_crashes() {
    use mnav_robot::keys::{KeyStyle, MessageType, RobotTopics};
    use mnav_robot::msgs::{CameraInfo, CompressedImage, Odometry, RosMessage};
    use mnav_robot::node::{Delivery, RosNode};
    use mnav_robot::rmw::Qos;

    // A server for a zenoh robot, and a peer that publishes garbage, an oversized image and NaN
    // odometry on its topics.
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let data = tempfile::tempdir().unwrap();
    let server = Serve::start_with(
        data.path(),
        &[
            "--robot",
            "zenoh",
            "--listen",
            &endpoint,
            "--max-image-pixels",
            "1000000",
        ],
    );
    let options = mnav_robot::config::ZenohOptions {
        connect: vec![endpoint.clone()],
        listen: vec!["tcp/127.0.0.1:0".into()],
        ..Default::default()
    };
    let (session, _) = mnav_robot::open_session(&options).unwrap();
    let topics = RobotTopics::new("").unwrap();
    let node = RosNode::new(&session, KeyStyle::Bridge, "", "fuzzer").unwrap();
    let image = node
        .publisher(
            &topics.image_compressed,
            MessageType::of::<CompressedImage>(),
            Qos::DEFAULT,
            Delivery::Urgent,
        )
        .unwrap();
    let info = node
        .publisher(
            &topics.camera_info,
            MessageType::of::<CameraInfo>(),
            Qos::DEFAULT,
            Delivery::Urgent,
        )
        .unwrap();
    let odom = node
        .publisher(
            &topics.odom,
            MessageType::of::<Odometry>(),
            Qos::DEFAULT,
            Delivery::Urgent,
        )
        .unwrap();
    assert!(
        odom.wait_for_subscribers(Duration::from_secs(10)).unwrap(),
        "the server subscribes"
    );
    let mut rng = Rng(0xfeed);
    let huge = CompressedImage {
        format: "png".into(),
        data: png_claiming(6000, 6000),
        ..Default::default()
    };
    let mut nan = Odometry::default();
    nan.pose.pose.position.x = f64::NAN;
    for n in 0..600 {
        let garbage: Vec<u8> = (0..rng.below(200)).map(|_| rng.next() as u8).collect();
        let publisher = [&image, &info, &odom][n % 3];
        match rng.below(4) {
            0 => publisher.put_payload(garbage).unwrap(),
            1 => image.put(&huge).unwrap(),
            2 => odom.put(&nan).unwrap(),
            _ => {
                // A valid header with a truncated body.
                let mut bytes = huge.to_cdr().unwrap();
                bytes.truncate(rng.below(bytes.len()));
                image.put_payload(bytes).unwrap();
            }
        }
        if n % 50 == 0 {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    // The newest refusal of each topic is what the robot state shows: end with the two that
    // matter (again until seen: the publishers drop samples under congestion).
    server.wait_for("the refusals counted and shown", |s| {
        image.put(&huge).unwrap();
        odom.put(&nan).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        let robot = s.ok("GET", "/api/v1/robots", None)[0].clone();
        let rejected: u64 = robot["topics"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t["rejected"].as_u64().unwrap())
            .sum();
        let warnings = robot["warnings"].to_string();
        rejected > 300 && warnings.contains("larger than the limit") && warnings.contains("NaN")
    });
    let robot = server.ok("GET", "/api/v1/robots", None)[0].clone();
    let warnings = robot["warnings"].to_string();
    assert!(warnings.contains("larger than the limit"), "{robot}");
    assert!(warnings.contains("NaN"), "{robot}");
    assert_eq!(
        robot["odometry"],
        Value::Null,
        "invalid odometry is not served: {robot}"
    );
    assert_eq!(robot["camera"], Value::Null, "no frame was taken: {robot}");
    assert_eq!(server.ok("GET", "/api/v1/health", None)["status"], "ok");
}
