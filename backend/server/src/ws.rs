//! `/api/v1/ws`: what a dashboard watches, and teleop in.
//!
//! Each connection is an operator session ([`crate::control::Session`]): the server issues its id
//! (secret to the connection, sent once in [`ServerMessage::Hello`]) and the client names itself
//! with `?name=`. Off loopback the connection needs the server's token (`?token=`, or the
//! `Authorization` header).
//!
//! Out: the hello, then [`ServerMessage::State`] ten times a second, events and job updates as they
//! happen (JSON text), and the newest camera frame and costmap as binary messages ([`BinaryKind`],
//! stamped with their capture time). The stream goes out in rounds — the newest camera frame,
//! costmap and state that changed since the last round, then a WebSocket ping — and the next round
//! waits for the client's pong: a client reading slowly gets fewer, fresh messages instead of a
//! queue of old ones in the socket buffers (a send buffer of one round, drop-stale, as
//! foxglove_bridge's send buffer limit). A client that takes longer than [`SEND_TIMEOUT`] to take
//! a message, or [`PONG_TIMEOUT`] to answer a round, is disconnected.
//!
//! In: [`ClientMessage`]s (JSON text, at most [`MAX_MESSAGE`] bytes).

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use mnav_protocol::api::{ClientMessage, LiveState, OperatorView, ServerMessage, Velocity};

use crate::api::error::ApiError;
use crate::api::extract::check_token;
use crate::control::Session;
use crate::{App, Encoded};

/// Largest client message (bytes).
pub const MAX_MESSAGE: usize = 16 * 1024;
/// State messages per second.
const STATE_PERIOD: Duration = Duration::from_millis(100);
/// A client that takes longer than this to accept a message is disconnected.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(5);
/// A client that does not answer a round's ping within this is disconnected.
pub const PONG_TIMEOUT: Duration = Duration::from_secs(30);
/// Dashboard connections at most.
pub const MAX_VIEWERS: usize = 64;
/// Longest operator name (characters).
pub const MAX_NAME: usize = 40;

/// Query parameters of the upgrade.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WsQuery {
    /// The operator's name, shown to others.
    pub name: Option<String>,
    pub token: Option<String>,
}

/// Checks an operator name: 1 to [`MAX_NAME`] printable characters, not only spaces.
pub fn valid_name(name: &str) -> bool {
    !name.trim().is_empty() && name.chars().count() <= MAX_NAME && !name.chars().any(char::is_control)
}

pub async fn upgrade(
    State(app): State<Arc<App>>,
    query: Result<Query<WsQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Response {
    let Query(query) = match query {
        Ok(q) => q,
        Err(e) => {
            return ApiError::bad_request(format!(
                "{} (the server issues operator ids: connect with name= to be named, and token= off loopback)",
                e.body_text()
            ))
            .into_response();
        }
    };
    if let Err(e) = check_token(&app, &headers, query.token.as_deref()) {
        return e.into_response();
    }
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => return ApiError::new(e.status(), e.body_text()).into_response(),
    };
    let name = match query.name {
        Some(n) if valid_name(&n) => n.trim().to_string(),
        Some(_) => {
            return ApiError::bad_request(format!("name must be 1 to {MAX_NAME} printable characters"))
                .into_response();
        }
        None => "guest".to_string(),
    };
    let Ok(permit) = app.viewers.clone().try_acquire_owned() else {
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("{MAX_VIEWERS} dashboards are connected already; try again later"),
        )
        .into_response();
    };
    let session = match app.control.open_session(&name) {
        Ok(s) => s,
        Err(e) => return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()).into_response(),
    };
    ws.max_message_size(MAX_MESSAGE)
        .max_frame_size(MAX_MESSAGE)
        .on_upgrade(move |socket| async move {
            let id = session.id.clone();
            run(app.clone(), socket, session).await;
            app.control.close_session(&id);
            drop(permit);
        })
}

/// The state message of this instant, as `client` (if any) sees it.
pub fn state_message(app: &App, client: Option<&Session>) -> ServerMessage {
    let now = Instant::now();
    let recording = app
        .recorder
        .active_id()
        .and_then(|id| app.store.recording(id).ok().flatten())
        .map(|r| r.public);
    let you = client.map(|s| {
        let (holds_lease, asked) = app.control.view(&s.id, now);
        OperatorView {
            name: s.name.clone(),
            holds_lease,
            asked,
        }
    });
    ServerMessage::State(Box::new(LiveState {
        control: app.control.status(now),
        navigation: app.navigator.status(),
        recording,
        robot: app.robot.info(),
        sim: crate::api::sim::sim_pose(app),
        compute: mnav_protocol::api::ComputeStatus {
            backend: app.compute.backend().into(),
            description: app.compute.description(),
            mast3r: app.mast3r.as_ref().map(|m| m.describe()),
        },
        storage: app.storage_status(),
        you,
        server_time: crate::store::now(),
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
fn apply(app: &App, session: &Session, message: ClientMessage) -> Result<(), String> {
    let now = Instant::now();
    let client = session.id.as_str();
    let result = match message {
        ClientMessage::Teleop { linear, angular } => {
            app.control.teleop(client, Velocity { linear, angular }, now)
        }
        ClientMessage::Estop { engaged } => {
            let done = app.control.estop(client, engaged, now);
            if engaged && done.is_ok() {
                app.hub
                    .event("warn", format!("emergency stop engaged by {}", session.name));
            }
            done
        }
        ClientMessage::Acquire {} => app.control.authorize(client, now),
        ClientMessage::Release {} => {
            app.control.release(client);
            Ok(())
        }
        ClientMessage::Request {} => {
            let done = app.control.request(client, now);
            if done.is_ok() && !app.control.view(client, now).0 {
                app.hub
                    .event("info", format!("{} asks for control", session.name));
            }
            done
        }
        ClientMessage::Answer { grant } => app.control.answer(client, grant, now),
    };
    result.map_err(|e| e.to_string())
}

/// What the next round carries.
#[derive(Debug, Default)]
struct Due {
    camera: bool,
    costmap: bool,
    state: bool,
}

impl Due {
    fn any(&self) -> bool {
        self.camera || self.costmap || self.state
    }
}

async fn run(app: Arc<App>, socket: WebSocket, session: Session) {
    let (mut tx, mut rx) = socket.split();
    let mut camera = app.hub.camera.subscribe();
    let mut costmap = app.hub.costmap.subscribe();
    let mut events = app.hub.events.subscribe();
    let mut shutdown = app.shutdown.subscribe();
    let mut ticker = tokio::time::interval(STATE_PERIOD);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let hello = ServerMessage::Hello {
        client: session.id.clone(),
        name: session.name.clone(),
        version: env!("CARGO_PKG_VERSION").into(),
    };
    let mut due = Due {
        camera: camera.borrow().is_some(),
        costmap: costmap.borrow().is_some(),
        state: true,
    };
    let mut round: u64 = 0;
    // The round whose pong is awaited, and when its ping went out.
    let mut awaiting: Option<(u64, Instant)> = None;
    let mut outbox: Vec<Message> = text(&hello).into_iter().collect();
    'session: loop {
        if awaiting.is_none() && due.any() {
            round += 1;
            if std::mem::take(&mut due.camera)
                && let Some(m) = binary(camera.borrow_and_update().as_ref())
            {
                outbox.push(m);
            }
            if std::mem::take(&mut due.costmap)
                && let Some(m) = binary(costmap.borrow_and_update().as_ref())
            {
                outbox.push(m);
            }
            if std::mem::take(&mut due.state)
                && let Some(m) = text(&state_message(&app, Some(&session)))
            {
                outbox.push(m);
            }
            outbox.push(Message::Ping(round.to_le_bytes().to_vec().into()));
            awaiting = Some((round, Instant::now()));
        }
        for message in outbox.drain(..) {
            match tokio::time::timeout(SEND_TIMEOUT, tx.send(message)).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => break 'session,
                Err(_) => {
                    tracing::info!("WebSocket client {} too slow; disconnected", session.name);
                    break 'session;
                }
            }
        }
        if let Some((_, sent)) = awaiting
            && sent.elapsed() > PONG_TIMEOUT
        {
            tracing::info!("WebSocket client {} stopped reading; disconnected", session.name);
            break;
        }
        let reply = tokio::select! {
            _ = ticker.tick() => {
                due.state = true;
                None
            }
            changed = camera.changed() => {
                if changed.is_err() { break }
                due.camera = true;
                None
            }
            changed = costmap.changed() => {
                if changed.is_err() { break }
                due.costmap = true;
                None
            }
            event = events.recv() => match event {
                Ok(m) => text(&m),
                // Missed events are not replayed; the state message carries the truth.
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => None,
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            },
            incoming = rx.next() => match incoming {
                Some(Ok(Message::Text(t))) => match serde_json::from_str::<ClientMessage>(&t) {
                    Ok(m) => apply(&app, &session, m)
                        .err()
                        .and_then(|reason| text(&ServerMessage::Error { reason })),
                    Err(e) => text(&ServerMessage::Error { reason: format!("bad message: {e}") }),
                },
                Some(Ok(Message::Binary(_))) => text(&ServerMessage::Error {
                    reason: "binary messages are not accepted; send JSON text".into(),
                }),
                Some(Ok(Message::Pong(payload))) => {
                    if awaiting.is_some_and(|(r, _)| payload.as_ref() == r.to_le_bytes()) {
                        awaiting = None;
                    }
                    None
                }
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => None,
            },
            _ = shutdown.changed() => break,
        };
        outbox.extend(reply);
    }
}

fn binary(encoded: Option<&Encoded>) -> Option<Message> {
    encoded.map(|e| Message::Binary(e.message.clone()))
}
