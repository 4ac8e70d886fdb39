//! Who may watch and drive, and what they see: a slow WebSocket reader gets fresh frames, never a
//! queue of old ones; the 3D view of a map is built once for all its viewers, and their number is
//! bounded; nobody takes or strips another operator's lease with a made-up id; off loopback nothing
//! but the health check and the page is served without the token; every error has one shape; path
//! ids are read strictly.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::{Duration, Instant};

use common::{Server, wait_for};
use futures_util::{SinkExt, StreamExt};
use mnav_tests::{http, http_with};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(addr: &str, query: &str) -> Socket {
    let url = format!("ws://{addr}/api/v1/ws?{query}");
    tokio_tungstenite::connect_async(url.as_str()).await.unwrap().0
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

fn connected(server: &Server) -> bool {
    server.ok("GET", "/api/v1/robots", None)[0]["connected"] == json!(true)
}

#[test]
fn a_slow_websocket_reader_never_gets_a_frame_older_than_a_second() {
    let server = Server::start();
    wait_for("the simulated robot", Duration::from_secs(20), || {
        connected(&server)
    });
    let addr = server.addr.clone();
    let (frames, oldest) = server.runtime.block_on(async {
        let mut socket = connect(&addr, "name=slow").await;
        let (mut frames, mut oldest) = (0, 0f64);
        let start = Instant::now();
        // Two messages a second for 12 s, as a client on a bad link or a busy tab reads.
        while start.elapsed() < Duration::from_secs(12) {
            let m = tokio::time::timeout(Duration::from_secs(5), socket.next())
                .await
                .expect("a message within 5 s")
                .unwrap()
                .unwrap();
            if let Message::Binary(b) = m {
                let (kind, _, captured_at, _) = mnav_protocol::api::BinaryKind::parse(&b).unwrap();
                if kind == mnav_protocol::api::BinaryKind::Camera {
                    frames += 1;
                    oldest = oldest.max(unix_now() - captured_at);
                }
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        (frames, oldest)
    });
    assert!(frames >= 3, "only {frames} camera frames in 12 s");
    assert!(
        oldest < 1.0,
        "a camera frame {oldest:.2} s old reached the slow reader"
    );
}

/// A recording turning in place, stopped, and its map.
fn small_map(server: &Server) -> i64 {
    let id = server.ok("POST", "/api/v1/recordings", None)["id"]
        .as_i64()
        .unwrap();
    wait_for("six frames", Duration::from_secs(60), || {
        server.ok(
            "POST",
            "/api/v1/teleop",
            Some(json!({"linear": 0.0, "angular": 1.0})),
        );
        server.ok("GET", &format!("/api/v1/recordings/{id}"), None)["frames"]
            .as_u64()
            .unwrap()
            >= 6
    });
    server.ok("POST", &format!("/api/v1/recordings/{id}/stop"), None);
    let job = server.ok("POST", "/api/v1/maps", Some(json!({"recording": id})))["id"]
        .as_i64()
        .unwrap();
    let mut map = 0;
    wait_for("the map", Duration::from_secs(120), || {
        let job = server.ok("GET", &format!("/api/v1/jobs/{job}"), None);
        assert_ne!(job["state"], "failed", "{job}");
        map = job["map"].as_i64().unwrap_or(0);
        job["state"] == "done"
    });
    map
}

#[test]
fn the_3d_view_of_a_map_is_built_once_for_all_its_viewers_and_viewers_are_bounded() {
    let server = Server::start();
    wait_for("the simulated robot", Duration::from_secs(20), || {
        connected(&server)
    });
    let map = small_map(&server);
    let addr = server.addr.clone();
    let viewers = mnav_server::meshcat::MAX_VIEWERS;
    let received = server.runtime.block_on(async {
        let mut sockets = Vec::new();
        for _ in 0..viewers {
            let url = format!("ws://{addr}/api/v1/meshcat?map={map}");
            sockets.push(tokio_tungstenite::connect_async(url.as_str()).await.unwrap().0);
        }
        // One more is refused with a reason.
        let url = format!("ws://{addr}/api/v1/meshcat?map={map}");
        match tokio_tungstenite::connect_async(url.as_str()).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(r)) => {
                assert_eq!(r.status(), 503);
                let body: Value = serde_json::from_slice(r.body().as_deref().unwrap()).unwrap();
                assert!(body["reason"].as_str().unwrap().contains("3D viewers"), "{body}");
            }
            other => panic!("expected a 503, got {other:?}"),
        }
        let mut received = Vec::new();
        for socket in &mut sockets {
            // The scene: frames' point clouds, the graph, the robot.
            let mut messages = 0;
            while messages < 3 {
                match tokio::time::timeout(Duration::from_secs(30), socket.next()).await {
                    Ok(Some(Ok(Message::Binary(_)))) => messages += 1,
                    Ok(Some(Ok(_))) => {}
                    other => panic!("no scene: {other:?}"),
                }
            }
            received.push(messages);
        }
        received
    });
    assert_eq!(received.len(), viewers);
    assert_eq!(
        server.app.meshcat.builds(),
        1,
        "the scene is built once and shared"
    );
}

#[test]
fn a_made_up_operator_id_neither_takes_nor_strips_nor_pins_the_lease() {
    let server = Server::start();
    let addr = server.addr.clone();
    server.runtime.block_on(async {
        let mut holder = connect(&addr, "name=Alice").await;
        let hello = loop {
            if let Some(Ok(Message::Text(t))) = holder.next().await {
                let v: Value = serde_json::from_str(&t).unwrap();
                if v["type"] == "hello" {
                    break v;
                }
            }
        };
        let id = hello["client"].as_str().unwrap().to_string();
        holder
            .send(Message::Text(json!({"type": "acquire"}).to_string().into()))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        // Naming the holder's id on a new socket is refused outright.
        let url = format!("ws://{addr}/api/v1/ws?client={id}");
        let refused = tokio_tungstenite::connect_async(url.as_str()).await;
        assert!(
            matches!(&refused, Err(tokio_tungstenite::tungstenite::Error::Http(r)) if r.status() == 400),
            "{refused:?}"
        );
        // Another socket's release and its coming and going leave Alice's lease alone.
        let mut other = connect(&addr, "name=Mallory").await;
        other
            .send(Message::Text(json!({"type": "release"}).to_string().into()))
            .await
            .unwrap();
        other.close(None).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let control = http(&addr, "GET", "/api/v1/control", None).unwrap().json();
        assert_eq!(control["lease_holder"], "Alice", "{control}");
        // Over REST: a name is not an id; Alice's own id acts as Alice.
        let forged = http_with(
            &addr,
            "DELETE",
            "/api/v1/control/lease",
            None,
            &[("X-Client-Id", "Alice")],
        )
        .unwrap();
        assert_eq!(forged.status, 401);
        let control = http(&addr, "GET", "/api/v1/control", None).unwrap().json();
        assert_eq!(control["lease_holder"], "Alice", "{control}");
        let released = http_with(
            &addr,
            "DELETE",
            "/api/v1/control/lease",
            None,
            &[("X-Client-Id", &id)],
        )
        .unwrap();
        assert_eq!(released.status, 200);
        assert_eq!(released.json()["lease_holder"], Value::Null);
        drop(holder);
    });
}

#[test]
fn off_loopback_nothing_but_the_health_check_and_the_page_is_served_without_the_token() {
    let token = "0123456789abcdef+/0123";
    let server = Server::start_with(&["--host", "0.0.0.0", "--token", token]);
    for path in [
        "/api/v1/robots",
        "/api/v1/recordings",
        "/api/v1/control",
        "/api/v1/openapi.json",
        "/api/v1/sim/floorplan.png",
        "/api/v1/meshcat",
        "/api/v1/ws",
    ] {
        let reply = http(&server.addr, "GET", path, None).unwrap();
        assert_eq!(reply.status, 401, "{path}");
        assert_eq!(reply.json()["error"], "unauthorized", "{path}");
    }
    assert_eq!(
        http(&server.addr, "GET", "/api/v1/health", None).unwrap().status,
        200
    );
    assert_eq!(http(&server.addr, "GET", "/", None).unwrap().status, 200);
    let bearer = format!("Bearer {token}");
    let reply = http_with(
        &server.addr,
        "GET",
        "/api/v1/robots",
        None,
        &[("Authorization", &bearer)],
    )
    .unwrap();
    assert_eq!(reply.status, 200);
    // The query form is percent-decoded ('+' and '/' are encoded by browsers).
    let encoded = "0123456789abcdef%2B%2F0123";
    let reply = http(
        &server.addr,
        "GET",
        &format!("/api/v1/robots?token={encoded}"),
        None,
    )
    .unwrap();
    assert_eq!(reply.status, 200);
    let addr = server.addr.clone();
    server.runtime.block_on(async {
        let mut socket = connect(&addr, &format!("name=owner&token={encoded}")).await;
        let first = tokio::time::timeout(Duration::from_secs(5), socket.next())
            .await
            .unwrap();
        assert!(matches!(first, Some(Ok(Message::Text(_)))), "{first:?}");
    });
}

#[test]
fn every_error_has_one_shape_and_ids_are_read_strictly() {
    let server = Server::start();
    let shaped = |reply: mnav_tests::Reply, status: u16| {
        assert_eq!(reply.status, status, "{}", String::from_utf8_lossy(&reply.body));
        assert_eq!(reply.header("content-type"), Some("application/json"));
        let body = reply.json();
        assert!(
            body["error"].is_string() && !body["reason"].as_str().unwrap().is_empty(),
            "{body}"
        );
        body
    };
    let big = format!("{{\"name\":\"{}\"}}", "x".repeat(70 * 1024));
    let body = shaped(
        http(&server.addr, "POST", "/api/v1/recordings", Some(&big)).unwrap(),
        413,
    );
    assert_eq!(body["error"], "too_large");
    // A WebSocket endpoint asked without an upgrade.
    shaped(http(&server.addr, "GET", "/api/v1/ws", None).unwrap(), 400);
    // Not GET outside /api/v1.
    let body = shaped(http(&server.addr, "POST", "/", Some("{}")).unwrap(), 405);
    assert_eq!(body["error"], "method_not_allowed");
    shaped(http(&server.addr, "DELETE", "/api/v1/health", None).unwrap(), 405);
    // A body that is not what its framing says.
    let mut stream = std::net::TcpStream::connect(&server.addr).unwrap();
    std::io::Write::write_all(
        &mut stream,
        b"POST /api/v1/teleop HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\nzz\r\n{}\r\n0\r\n\r\n",
    )
    .unwrap();
    let mut raw = Vec::new();
    std::io::Read::read_to_end(&mut stream, &mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw);
    assert!(text.starts_with("HTTP/1.1 400"), "{text}");
    assert!(text.contains("\"error\":\"bad_request\""), "{text}");

    // What hyper itself refuses (a garbled request line, a bad Content-Length, a URI too long)
    // gets the same body.
    for (raw, status) in [
        (b"GARBAGE\r\n\r\n".to_vec(), "400"),
        (
            b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n".to_vec(),
            "400",
        ),
        (
            [b"GET /".as_slice(), &[b'a'; 70_000], b" HTTP/1.1\r\n\r\n"].concat(),
            "414",
        ),
    ] {
        let mut stream = std::net::TcpStream::connect(&server.addr).unwrap();
        std::io::Write::write_all(&mut stream, &raw).unwrap();
        let mut reply = Vec::new();
        std::io::Read::read_to_end(&mut stream, &mut reply).unwrap();
        let text = String::from_utf8_lossy(&reply);
        assert!(text.starts_with(&format!("HTTP/1.1 {status}")), "{text}");
        let body: Value = serde_json::from_str(text.split_once("\r\n\r\n").unwrap().1).unwrap();
        assert!(body["error"].is_string() && body["reason"].is_string(), "{text}");
    }

    // `+1` and `01` are not recording 1.
    let id = server.ok("POST", "/api/v1/recordings", None)["id"]
        .as_i64()
        .unwrap();
    server.ok("POST", &format!("/api/v1/recordings/{id}/stop"), None);
    for bad in [
        format!("+{id}"),
        format!("0{id}"),
        format!("{id}.0"),
        format!(" {id}"),
    ] {
        let reply = http(
            &server.addr,
            "DELETE",
            &format!("/api/v1/recordings/{}", bad.replace(' ', "%20")),
            None,
        )
        .unwrap();
        shaped(reply, 400);
    }
    assert_eq!(
        server.ok("GET", &format!("/api/v1/recordings/{id}"), None)["id"],
        id
    );
}

#[test]
fn a_request_for_control_is_answered_by_the_holder_or_granted_when_it_is_not() {
    let server = Server::start();
    server.ok(
        "PUT",
        "/api/v1/settings",
        Some(json!({"lease_timeout_seconds": 60})),
    );
    // The settings call took the lease for the anonymous api operator; give it back.
    server.ok("DELETE", "/api/v1/control/lease", None);
    let addr = server.addr.clone();
    server.runtime.block_on(async {
        let mut alice = connect(&addr, "name=Alice").await;
        let mut bob = connect(&addr, "name=Bob").await;
        let send = |m: Value| Message::Text(m.to_string().into());
        alice.send(send(json!({"type": "acquire"}))).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        bob.send(send(json!({"type": "request"}))).await.unwrap();
        // Alice is asked, refuses; Bob asks again and Alice stays silent: Bob gets it.
        let asked = next_state(&mut alice, |s| s["you"]["asked"] == true).await;
        assert_eq!(asked["control"]["request"]["from"], "Bob", "{asked}");
        alice
            .send(send(json!({"type": "answer", "grant": false})))
            .await
            .unwrap();
        next_state(&mut bob, |s| {
            s["control"]["request"].is_null() && s["control"]["lease_holder"] == "Alice"
        })
        .await;
        bob.send(send(json!({"type": "request"}))).await.unwrap();
        let started = Instant::now();
        next_state(&mut bob, |s| s["you"]["holds_lease"] == true).await;
        let waited = started.elapsed();
        assert!(
            waited >= Duration::from_secs(9),
            "granted after {waited:?}, before the holder's time to answer"
        );
        let alice_sees = next_state(&mut alice, |_| true).await;
        assert_eq!(alice_sees["control"]["lease_holder"], "Bob");
        assert_eq!(alice_sees["you"]["holds_lease"], false);
    });
}

/// The next state message on `socket` for which `holds` is true (within 15 s).
async fn next_state(socket: &mut Socket, holds: impl Fn(&Value) -> bool) -> Value {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(15);
    loop {
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        let m = tokio::time::timeout(left, socket.next())
            .await
            .expect("the state in time")
            .unwrap()
            .unwrap();
        if let Message::Text(t) = m {
            let v: Value = serde_json::from_str(&t).unwrap();
            if v["type"] == "state" && holds(&v) {
                return v;
            }
        }
    }
}
