//! The dashboard's WebSocket: teleop in drives the simulated robot and the watchdog stops it when
//! the messages stop; a second operator only watches while the first holds the lease; off loopback a
//! connection needs the token.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::Duration;

use common::{Server, wait_for};
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(addr: &str, query: &str) -> Socket {
    let url = format!("ws://{addr}/api/v1/ws?{query}");
    tokio_tungstenite::connect_async(url.as_str()).await.unwrap().0
}

/// The next text message of `kind` within a few seconds.
async fn next_of(socket: &mut Socket, kind: &str) -> Value {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        let message = tokio::time::timeout(left, socket.next())
            .await
            .unwrap_or_else(|_| panic!("no {kind} message within 5 s"))
            .unwrap()
            .unwrap();
        if let Message::Text(t) = message {
            let v: Value = serde_json::from_str(&t).unwrap();
            if v["type"] == kind {
                return v;
            }
        }
    }
}

/// The first state message (within 5 s) for which `holds` is true.
async fn state_where(socket: &mut Socket, what: &str, holds: impl Fn(&Value) -> bool) -> Value {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        assert!(
            tokio::time::Instant::now() < deadline,
            "no state with {what} within 5 s"
        );
        let state = next_of(socket, "state").await;
        if holds(&state) {
            return state;
        }
    }
}

async fn send(socket: &mut Socket, message: Value) {
    socket
        .send(Message::Text(message.to_string().into()))
        .await
        .unwrap();
}

#[test]
fn teleop_over_the_websocket_drives_and_the_lease_holder_alone_may() {
    let server = Server::start();
    wait_for("the simulated robot", Duration::from_secs(20), || {
        server.ok("GET", "/api/v1/robots", None)[0]["connected"] == json!(true)
    });
    let start = server.sim_pose();
    let addr = server.addr.clone();
    server.runtime.block_on(async {
        let mut operator = connect(&addr, "name=op-one").await;
        let hello = next_of(&mut operator, "hello").await;
        assert_eq!(hello["name"], "op-one");
        let secret = hello["client"].as_str().unwrap().to_string();
        assert_eq!(secret.len(), 32, "the server issues a 128-bit id: {hello}");
        for _ in 0..20 {
            send(
                &mut operator,
                json!({"type": "teleop", "linear": 0.4, "angular": 0.0}),
            )
            .await;
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        state_where(&mut operator, "op-one holding the lease", |s| {
            s["control"]["lease_holder"] == "op-one"
        })
        .await;

        let mut other = connect(&addr, "name=op-two").await;
        let other_hello = next_of(&mut other, "hello").await;
        assert_ne!(other_hello["client"], hello["client"]);
        send(
            &mut other,
            json!({"type": "teleop", "linear": 0.4, "angular": 0.0}),
        )
        .await;
        let refused = next_of(&mut other, "error").await;
        assert!(
            refused["reason"].as_str().unwrap().contains("op-one"),
            "{refused}"
        );
        send(&mut other, json!({"type": "fly"})).await;
        let bad = next_of(&mut other, "error").await;
        assert!(bad["reason"].as_str().unwrap().contains("bad message"), "{bad}");
        // Anyone may stop the robot; only the holder may release the stop.
        send(&mut other, json!({"type": "estop", "engaged": true})).await;
        state_where(&mut operator, "the e-stop engaged", |s| {
            s["control"]["mode"] == "estop"
        })
        .await;
        send(&mut other, json!({"type": "estop", "engaged": false})).await;
        assert!(
            next_of(&mut other, "error").await["reason"]
                .as_str()
                .unwrap()
                .contains("lease")
        );
        send(&mut operator, json!({"type": "estop", "engaged": false})).await;
        // Closing the socket gives the lease up.
        operator.close(None).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        send(&mut other, json!({"type": "acquire"})).await;
        let state = state_where(&mut other, "op-two holding the lease, e-stop released", |s| {
            s["control"]["lease_holder"] == "op-two" && s["control"]["estop"] == false
        })
        .await;
        assert_eq!(state["you"]["holds_lease"], true);
        assert!(
            !state.to_string().contains(&secret),
            "ids are never shown to others"
        );
    });
    let moved = server.sim_pose();
    let distance = (moved.x - start.x).hypot(moved.z - start.z);
    assert!(distance > 0.2, "teleop moved the robot {distance:.2} m");
    // The watchdog stopped it: no further motion now that nobody drives.
    std::thread::sleep(Duration::from_millis(400));
    let a = server.sim_pose();
    std::thread::sleep(Duration::from_millis(500));
    let b = server.sim_pose();
    assert!((a.x - b.x).hypot(a.z - b.z) < 1e-4, "still moving: {a:?} → {b:?}");
}

#[test]
fn off_loopback_a_websocket_needs_the_token() {
    let token = "fedcba9876543210fedcba";
    let server = Server::start_with(&["--host", "0.0.0.0", "--token", token]);
    let addr = server.addr.clone();
    server.runtime.block_on(async {
        // Without the token there is no stream at all (the camera shows someone's home).
        let refused = tokio_tungstenite::connect_async(format!("ws://{addr}/api/v1/ws?name=visitor"))
            .await
            .unwrap_err();
        match refused {
            tokio_tungstenite::tungstenite::Error::Http(response) => {
                assert_eq!(response.status(), 401);
                let body: Value = serde_json::from_slice(response.body().as_deref().unwrap()).unwrap();
                assert_eq!(body["error"], "unauthorized", "{body}");
            }
            other => panic!("expected a 401, got {other}"),
        }
        let mut watcher = connect(&addr, &format!("name=visitor&token={token}")).await;
        next_of(&mut watcher, "state").await;
        // Engaging the e-stop is always allowed.
        send(&mut watcher, json!({"type": "estop", "engaged": true})).await;
        let mut operator = connect(&addr, &format!("name=owner&token={token}")).await;
        send(&mut operator, json!({"type": "estop", "engaged": false})).await;
        send(
            &mut operator,
            json!({"type": "teleop", "linear": 0.2, "angular": 0.0}),
        )
        .await;
        state_where(
            &mut operator,
            "the owner holding the lease, e-stop released",
            |s| s["control"]["lease_holder"] == "owner" && s["control"]["estop"] == false,
        )
        .await;
    });
}
