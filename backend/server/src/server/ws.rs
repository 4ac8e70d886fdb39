//! `/api/v1/ws`: what a dashboard watches, and teleop in.
//!
//! Out: a [`ServerMessage::Hello`], then [`ServerMessage::State`] ten times a second, events and job
//! updates as they happen (JSON text), and the newest camera frame and costmap as binary messages
//! ([`BinaryKind`]). Frames go through `watch` channels: a slow client gets the newest frame when it
//! is ready for one, never a growing queue. A client that cannot take a message for
//! [`SEND_TIMEOUT`] is dropped.
//!
//! In: [`ClientMessage`]s (JSON text, at most [`MAX_MESSAGE`] bytes). Connect with
//! `?client=<id>` to act as a named operator (the dashboard keeps its id across reloads) and, when
//! the server has one, `&token=<token>` to be allowed to control; without the token a connection
//! only watches.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use mnav_protocol::api::{ClientMessage, LiveState, ServerMessage, Velocity};

use super::api::{ApiError, request_token, token_matches, valid_client_id};
use super::{App, Encoded};

/// Largest client message (bytes).
pub const MAX_MESSAGE: usize = 16 * 1024;
/// State messages per second.
const STATE_PERIOD: Duration = Duration::from_millis(100);
/// A client that takes longer than this to accept a message is disconnected.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(5);

/// Query parameters of the upgrade.
#[derive(Debug, serde::Deserialize)]
pub struct WsQuery {
    pub client: Option<String>,
    pub token: Option<String>,
}

static WATCHERS: AtomicU64 = AtomicU64::new(1);

pub async fn upgrade(
    State(app): State<Arc<App>>,
    Query(query): Query<WsQuery>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    let client = match query.client {
        Some(c) if valid_client_id(&c) => c,
        Some(_) => {
            return ApiError::bad_request("client must be 1 to 64 letters, digits, '_', '.' or '-'")
                .into_response();
        }
        None => format!("watcher-{}", WATCHERS.fetch_add(1, Ordering::Relaxed)),
    };
    let may_control = match &app.token {
        None => true,
        Some(expected) => {
            let given = query.token.as_deref().or_else(|| request_token(&headers, None));
            given.is_some_and(|t| token_matches(expected, t))
        }
    };
    ws.max_message_size(MAX_MESSAGE)
        .max_frame_size(MAX_MESSAGE)
        .on_upgrade(move |socket| session(app, socket, client, may_control))
}

/// The state message of this instant.
pub fn state_message(app: &App) -> ServerMessage {
    let recording = app
        .recorder
        .active_id()
        .and_then(|id| app.store.recording(id).ok().flatten())
        .map(|r| r.public);
    ServerMessage::State(Box::new(LiveState {
        control: app.control.status(Instant::now()),
        navigation: app.navigator.status(),
        recording,
        robot: app.robot.info(),
        sim: super::api::sim_pose(app),
        compute: mnav_protocol::api::ComputeStatus {
            backend: app.compute.backend().into(),
            description: app.compute.description(),
        },
    }))
}

fn text(message: &ServerMessage) -> Option<Message> {
    match serde_json::to_string(message) {
        Ok(t) => Some(Message::Text(t.into())),
        Err(e) => {
            tracing::warn!("encoding a WebSocket message: {e}");
            None
        }
    }
}

/// Applies one client message; `Err` is the reason sent back.
fn apply(app: &App, client: &str, may_control: bool, message: ClientMessage) -> Result<(), String> {
    let now = Instant::now();
    let needs_control = !matches!(
        message,
        ClientMessage::Estop { engaged: true } | ClientMessage::Release
    );
    if needs_control && !may_control {
        return Err("this connection only watches: connect with the server's token to control".into());
    }
    match message {
        ClientMessage::Teleop { linear, angular } => app
            .control
            .teleop(client, Velocity { linear, angular }, now)
            .map_err(|e| e.to_string()),
        ClientMessage::Estop { engaged } => {
            app.control
                .estop(client, engaged, now)
                .map_err(|e| e.to_string())?;
            if engaged {
                app.hub
                    .event("warn", format!("emergency stop engaged by {client}"));
            }
            Ok(())
        }
        ClientMessage::Acquire => app.control.authorize(client, now).map_err(|e| e.to_string()),
        ClientMessage::Release => {
            app.control.release(client);
            Ok(())
        }
    }
}

async fn session(app: Arc<App>, socket: WebSocket, client: String, may_control: bool) {
    let (mut tx, mut rx) = socket.split();
    let mut camera = app.hub.camera.subscribe();
    let mut costmap = app.hub.costmap.subscribe();
    let mut events = app.hub.events.subscribe();
    let mut shutdown = app.shutdown.subscribe();
    let mut ticker = tokio::time::interval(STATE_PERIOD);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let hello = ServerMessage::Hello {
        client: client.clone(),
        version: env!("CARGO_PKG_VERSION").into(),
    };
    let mut outbox: Option<Message> = text(&hello);
    loop {
        if let Some(message) = outbox.take() {
            match tokio::time::timeout(SEND_TIMEOUT, tx.send(message)).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => break,
                Err(_) => {
                    tracing::info!("WebSocket client {client} too slow; disconnected");
                    break;
                }
            }
        }
        outbox = tokio::select! {
            _ = ticker.tick() => {
                app.control.keep_alive(&client, Instant::now());
                text(&state_message(&app))
            }
            changed = camera.changed() => {
                if changed.is_err() { break }
                binary(camera.borrow_and_update().as_ref())
            }
            changed = costmap.changed() => {
                if changed.is_err() { break }
                binary(costmap.borrow_and_update().as_ref())
            }
            event = events.recv() => match event {
                Ok(m) => text(&m),
                // Missed events are not replayed; the state message carries the truth.
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => None,
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            },
            incoming = rx.next() => match incoming {
                Some(Ok(Message::Text(t))) => match serde_json::from_str::<ClientMessage>(&t) {
                    Ok(m) => apply(&app, &client, may_control, m)
                        .err()
                        .and_then(|reason| text(&ServerMessage::Error { reason })),
                    Err(e) => text(&ServerMessage::Error { reason: format!("bad message: {e}") }),
                },
                Some(Ok(Message::Binary(_))) => text(&ServerMessage::Error {
                    reason: "binary messages are not accepted; send JSON text".into(),
                }),
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => None,
            },
            _ = shutdown.changed() => break,
        };
    }
    app.control.release(&client);
}

fn binary(encoded: Option<&Encoded>) -> Option<Message> {
    encoded.map(|e| Message::Binary(e.message.as_ref().clone().into()))
}
