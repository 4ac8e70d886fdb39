//! The REST API under `/api/v1` (see [`super::openapi`] for the document).
//!
//! Errors are JSON [`ApiErrorBody`]s with a 4xx status saying what was wrong with the request,
//! or 500 when the server failed; extractor rejections (bad JSON, wrong types, bad path ids) are
//! turned into the same shape. Request bodies are limited to [`MAX_BODY`].
//!
//! Control actions (every method but `GET`) name their operator in `X-Client-Id`: an id the server
//! issued (a dashboard's WebSocket session), or none for the anonymous `api` operator. When the
//! server has a token (it listens beyond loopback) every request but `GET /health` carries it as
//! `Authorization: Bearer <token>` (or `?token=`, percent-encoded, for WebSockets).
//!
//! Every error response, whoever makes it (a handler, an extractor, a layer, the router), has the
//! [`ApiErrorBody`] shape: [`error_shape`] rewrites the few that axum and tower make as plain text
//! or empty bodies. Path ids are canonical decimal numbers (`+1` and `01` name nothing).

use std::sync::Arc;
use std::time::Instant;

use axum::extract::rejection::PathRejection;
use axum::extract::{FromRequest, FromRequestParts, Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use mnav_protocol::api::*;

use super::maps::{BuildRequest, LoadedMap, bbox, build_options};
use super::nav::{NavFrame, NavRun};
use super::{App, Encoded, media};

/// Largest request body accepted (bytes).
pub const MAX_BODY: usize = 64 * 1024;

/// An error response.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub reason: String,
}

impl ApiError {
    pub fn new(status: StatusCode, reason: impl Into<String>) -> Self {
        Self {
            status,
            reason: reason.into(),
        }
    }

    pub fn bad_request(reason: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, reason)
    }

    pub fn not_found(what: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, what)
    }

    pub fn conflict(reason: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, reason)
    }

    fn internal(e: impl std::fmt::Display) -> Self {
        tracing::error!("request failed: {e}");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
    }
}

/// The [`ApiErrorBody::error`] code of a status.
pub fn code(status: StatusCode) -> &'static str {
    match status {
        StatusCode::BAD_REQUEST | StatusCode::UNPROCESSABLE_ENTITY => "bad_request",
        StatusCode::NOT_FOUND => "not_found",
        StatusCode::CONFLICT => "conflict",
        StatusCode::UNAUTHORIZED => "unauthorized",
        StatusCode::FORBIDDEN => "forbidden",
        StatusCode::PAYLOAD_TOO_LARGE
        | StatusCode::URI_TOO_LONG
        | StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE => "too_large",
        StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
        StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
        StatusCode::INSUFFICIENT_STORAGE => "insufficient_storage",
        StatusCode::REQUEST_TIMEOUT => "timeout",
        StatusCode::SERVICE_UNAVAILABLE => "unavailable",
        _ => "internal",
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ApiErrorBody {
            error: code(self.status).to_string(),
            reason: self.reason,
        };
        (self.status, Json(body)).into_response()
    }
}

impl From<super::store::StoreError> for ApiError {
    fn from(e: super::store::StoreError) -> Self {
        if e.is_disk_full() {
            return Self::new(StatusCode::INSUFFICIENT_STORAGE, e.to_string());
        }
        if matches!(e, super::store::StoreError::Gone { .. }) {
            return Self::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string());
        }
        Self::internal(e)
    }
}

impl From<super::control::ControlError> for ApiError {
    fn from(e: super::control::ControlError) -> Self {
        use super::control::ControlError::*;
        let status = match e {
            LeaseHeld { .. } | Estopped | NoRequest => StatusCode::CONFLICT,
            Invalid(_) => StatusCode::BAD_REQUEST,
            UnknownClient => StatusCode::UNAUTHORIZED,
            TooManySessions => StatusCode::SERVICE_UNAVAILABLE,
        };
        Self::new(status, e.to_string())
    }
}

type ApiResult<T> = Result<T, ApiError>;

/// `Json<T>` whose rejections are [`ApiError`]s with the reason.
#[derive(Debug)]
pub struct ApiJson<T>(pub T);

impl<T: serde::de::DeserializeOwned> FromRequest<Arc<App>> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, app: &Arc<App>) -> Result<Self, Self::Rejection> {
        let json = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<mime_type::Essence>().ok())
            .is_some_and(|m| m.is_json());
        if !json {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "Expected request with `Content-Type: application/json`",
            ));
        }
        let BodyBytes(bytes) = BodyBytes::from_request(req, app).await?;
        let value: serde_json::Value = serde_json::from_slice(&bytes)
            .map_err(|e| ApiError::bad_request(format!("bad JSON body: {e}")))?;
        // Every body is a JSON object (serde would also take a struct as an array of its fields).
        if !value.is_object() {
            return Err(ApiError::bad_request("the body must be a JSON object"));
        }
        serde_json::from_value(value)
            .map(Self)
            .map_err(|e| ApiError::bad_request(format!("bad request body: {e}")))
    }
}

/// A request body, read whole within the server's body timeout and [`MAX_BODY`].
#[derive(Debug)]
pub struct BodyBytes(pub axum::body::Bytes);

impl FromRequest<Arc<App>> for BodyBytes {
    type Rejection = ApiError;

    async fn from_request(req: Request, app: &Arc<App>) -> Result<Self, Self::Rejection> {
        let deadline = app.http_limits.body_timeout;
        match tokio::time::timeout(deadline, axum::body::Bytes::from_request(req, app)).await {
            Ok(Ok(bytes)) => Ok(Self(bytes)),
            Ok(Err(rejection)) => Err(ApiError::new(rejection.status(), rejection.body_text())),
            Err(_) => Err(ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                format!(
                    "the request body did not arrive within {:.0} s",
                    deadline.as_secs_f64()
                ),
            )),
        }
    }
}

mod mime_type {
    /// The `type/subtype` of a content type, for the JSON check.
    #[derive(Debug)]
    pub struct Essence(String);

    impl std::str::FromStr for Essence {
        type Err = ();
        fn from_str(s: &str) -> Result<Self, ()> {
            Ok(Self(
                s.split(';')
                    .next()
                    .unwrap_or_default()
                    .trim()
                    .to_ascii_lowercase(),
            ))
        }
    }

    impl Essence {
        pub fn is_json(&self) -> bool {
            self.0 == "application/json" || (self.0.starts_with("application/") && self.0.ends_with("+json"))
        }
    }
}

/// A JSON body that may be left out (then `T::default()`).
fn optional_json<T: Default + serde::de::DeserializeOwned>(body: &[u8]) -> ApiResult<T> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(T::default());
    }
    let value: serde_json::Value =
        serde_json::from_slice(body).map_err(|e| ApiError::bad_request(format!("bad JSON body: {e}")))?;
    if !value.is_object() {
        return Err(ApiError::bad_request("the body must be a JSON object"));
    }
    serde_json::from_value(value).map_err(|e| ApiError::bad_request(format!("bad request body: {e}")))
}

/// `Path<T>` whose rejections are [`ApiError`]s.
#[derive(Debug)]
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, Self::Rejection> {
        // Numeric ids must be canonical: serde would also read `+1` or `01` as 1.
        if let Ok(raw) = axum::extract::RawPathParams::from_request_parts(parts, state).await {
            for (name, value) in &raw {
                if matches!(name, "id" | "index") && !canonical_number(value) {
                    return Err(ApiError::bad_request(format!(
                        "bad path: {name} must be a decimal number without sign or leading zeros, got {value:?}"
                    )));
                }
            }
        }
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(v)) => Ok(Self(v)),
            Err(rejection) => Err(path_rejection(rejection)),
        }
    }
}

/// `0`, or digits without a leading zero.
fn canonical_number(text: &str) -> bool {
    !text.is_empty() && text.bytes().all(|b| b.is_ascii_digit()) && (text == "0" || !text.starts_with('0'))
}

fn path_rejection(rejection: PathRejection) -> ApiError {
    ApiError::bad_request(format!("bad path: {}", rejection.body_text()))
}

/// The operator behind a request: `X-Client-Id`, an id the server issued; `api` without one.
#[derive(Debug)]
pub struct ClientId(pub String);

impl FromRequestParts<Arc<App>> for ClientId {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        app: &Arc<App>,
    ) -> Result<Self, Self::Rejection> {
        match parts.headers.get("x-client-id") {
            None => Ok(Self(super::control::ANONYMOUS.into())),
            Some(v) => match v.to_str() {
                Ok(id) if app.control.known(id) => Ok(Self(id.to_string())),
                _ => Err(ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "unknown X-Client-Id: operator ids are issued by the server (the WebSocket's hello message); leave it out to act as the anonymous api operator",
                )),
            },
        }
    }
}

/// Constant-time comparison (the token must not leak through timing).
pub fn token_matches(expected: &str, given: &str) -> bool {
    let (a, b) = (expected.as_bytes(), given.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token a request carries: `Authorization: Bearer …` or `?token=…` (percent-encoded).
pub fn request_token(headers: &HeaderMap, query: Option<&str>) -> Option<String> {
    if let Some(v) = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok())
        && let Some(t) = v.strip_prefix("Bearer ")
    {
        return Some(t.trim().to_string());
    }
    let query = query?;
    serde_urlencoded::from_str::<Vec<(String, String)>>(query)
        .ok()?
        .into_iter()
        .find_map(|(k, v)| (k == "token").then_some(v))
}

/// Refuses a request without the server's token, when it has one.
pub fn check_token(app: &App, headers: &HeaderMap, query_token: Option<&str>) -> Result<(), ApiError> {
    let Some(expected) = &app.token else {
        return Ok(());
    };
    let given = request_token(headers, None).or_else(|| query_token.map(str::to_string));
    if given.is_some_and(|t| token_matches(expected, &t)) {
        return Ok(());
    }
    Err(ApiError::new(
        StatusCode::UNAUTHORIZED,
        "this server listens beyond loopback: every request but /api/v1/health needs its token (`Authorization: Bearer <token>`, or `?token=` on WebSockets)",
    ))
}

/// Off loopback, everything under `/api/v1` but the health check needs the token (the camera
/// stream shows the inside of someone's home).
async fn require_token(State(app): State<Arc<App>>, request: Request, next: Next) -> Response {
    let open = request.method() == Method::GET && request.uri().path() == "/health";
    if !open {
        let query_token = request_token(&HeaderMap::new(), request.uri().query());
        if let Err(e) = check_token(&app, request.headers(), query_token.as_deref()) {
            return e.into_response();
        }
    }
    next.run(request).await
}

/// Gives every error response the [`ApiErrorBody`] shape: the ones axum and tower make themselves
/// (405 without a body, 413 or 400 as plain text, a failed WebSocket upgrade) are rewritten, with
/// their text as the reason.
pub async fn error_shape(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if is_json {
        return response;
    }
    let (parts, body) = response.into_parts();
    let text = axum::body::to_bytes(body, 64 * 1024)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let reason = if text.is_empty() {
        match status {
            StatusCode::METHOD_NOT_ALLOWED => "method not allowed on this endpoint".to_string(),
            s => s.canonical_reason().unwrap_or("error").to_lowercase(),
        }
    } else {
        text
    };
    let mut shaped = ApiError::new(status, reason).into_response();
    // Keep what the original said about the protocol (Allow, Retry-After, Sec-WebSocket-Version).
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            shaped.headers_mut().insert(name.clone(), value.clone());
        }
    }
    shaped
}

async fn fallback() -> ApiError {
    ApiError::not_found("no such endpoint (see /api/v1/openapi.json)")
}

/// The whole app: `/api/v1`, the WebSocket and the dashboard.
pub fn router(app: Arc<App>) -> Router {
    let api = Router::new()
        .route("/health", get(health))
        .route("/openapi.json", get(openapi))
        .route("/robots", get(robots))
        .route("/robots/{robot}", get(robot))
        .route("/control", get(control_status))
        .route("/control/lease", post(acquire_lease).delete(release_lease))
        .route("/teleop", post(teleop))
        .route("/estop", post(estop))
        .route("/recordings", get(list_recordings).post(start_recording))
        .route("/recordings/{id}", get(get_recording).delete(delete_recording))
        .route("/recordings/{id}/stop", post(stop_recording))
        .route("/recordings/{id}/frames", get(recording_frames))
        .route(
            "/recordings/{id}/frames/{index}/image",
            get(recording_frame_image),
        )
        .route("/maps", get(list_maps).post(build_map))
        .route("/maps/{id}", get(get_map).delete(delete_map))
        .route("/maps/{id}/frames/{index}/image", get(map_frame_image))
        .route("/maps/{id}/goals", get(list_goals).post(create_goal))
        .route("/goals/{id}", get(get_goal).delete(delete_goal))
        .route("/goals/{id}/mask", get(goal_mask))
        .route("/jobs", get(list_jobs))
        .route("/jobs/{id}", get(get_job))
        .route("/jobs/{id}/cancel", post(cancel_job))
        .route("/navigation", get(navigation_status))
        .route("/navigation/history", get(navigation_history))
        .route("/navigation/start", post(start_navigation))
        .route("/navigation/pause", post(pause_navigation))
        .route("/navigation/resume", post(resume_navigation))
        .route("/navigation/stop", post(stop_navigation))
        .route("/settings", get(get_settings).put(put_settings))
        .route("/sim", get(sim_pose_handler))
        .route("/sim/reset", post(sim_reset))
        .route("/sim/floorplan", get(floorplan_info))
        .route("/sim/floorplan.png", get(floorplan_png))
        .route("/ws", get(super::ws::upgrade))
        .route("/meshcat", get(super::meshcat::upgrade))
        .fallback(fallback)
        .layer(axum::middleware::from_fn_with_state(app.clone(), require_token))
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY));
    Router::new()
        .nest("/api/v1", api)
        .fallback(dashboard)
        .layer(axum::middleware::from_fn(error_shape))
        .with_state(app)
}

/// The dashboard build (`static/`, from `frontend/`), inside the binary.
#[derive(rust_embed::RustEmbed)]
#[folder = "../../static/"]
struct Dashboard;

/// A file of the dashboard; paths without one (client-side views) get `index.html`.
async fn dashboard(method: Method, uri: axum::http::Uri) -> Response {
    if method != Method::GET && method != Method::HEAD {
        return ApiError::new(
            StatusCode::METHOD_NOT_ALLOWED,
            format!("{method} {uri}: the dashboard's pages are read with GET; the API is under /api/v1"),
        )
        .into_response();
    }
    let path = uri.path().trim_start_matches('/');
    let (name, file) = match Dashboard::get(path) {
        Some(file) if !path.is_empty() => (path, file),
        _ => match Dashboard::get("index.html") {
            Some(file) => ("index.html", file),
            None => {
                return ApiError::not_found("the dashboard is not built (npm run build in frontend/)")
                    .into_response();
            }
        },
    };
    // Vite names assets by content hash: they never change; the page itself always revalidates.
    let cache = if name.starts_with("assets/") {
        "public, max-age=31536000, immutable"
    } else {
        "no-cache"
    };
    (
        [
            (header::CONTENT_TYPE, file.metadata.mimetype().to_string()),
            (header::CACHE_CONTROL, cache.to_string()),
        ],
        file.data.into_owned(),
    )
        .into_response()
}

async fn health(State(app): State<Arc<App>>) -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        uptime_seconds: app.started.elapsed().as_secs_f64(),
        token_required: app.token.is_some(),
    })
}

async fn openapi() -> impl IntoResponse {
    Json(super::openapi::document())
}

async fn robots(State(app): State<Arc<App>>) -> Json<Vec<RobotInfo>> {
    Json(vec![app.robot.info()])
}

async fn robot(State(app): State<Arc<App>>, ApiPath(id): ApiPath<String>) -> ApiResult<Json<RobotInfo>> {
    if id != app.robot.id {
        return Err(ApiError::not_found(format!(
            "no robot {id:?} (this server drives {:?})",
            app.robot.id
        )));
    }
    Ok(Json(app.robot.info()))
}

async fn control_status(State(app): State<Arc<App>>) -> Json<ControlStatus> {
    Json(app.control.status(Instant::now()))
}

async fn acquire_lease(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> ApiResult<Json<ControlStatus>> {
    app.control.authorize(&client, Instant::now())?;
    Ok(Json(app.control.status(Instant::now())))
}

async fn release_lease(State(app): State<Arc<App>>, ClientId(client): ClientId) -> Json<ControlStatus> {
    app.control.release(&client);
    Json(app.control.status(Instant::now()))
}

async fn teleop(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiJson(v): ApiJson<Velocity>,
) -> ApiResult<Json<ControlStatus>> {
    app.control.teleop(&client, v, Instant::now())?;
    Ok(Json(app.control.status(Instant::now())))
}

async fn estop(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiJson(request): ApiJson<EstopRequest>,
) -> ApiResult<Json<ControlStatus>> {
    app.control.estop(&client, request.engaged, Instant::now())?;
    if request.engaged {
        app.hub.event(
            "warn",
            format!("emergency stop engaged by {}", app.control.name_of(&client)),
        );
    }
    Ok(Json(app.control.status(Instant::now())))
}

fn recording_or_404(app: &App, id: i64) -> ApiResult<super::store::RecordingRow> {
    app.store
        .recording(id)?
        .ok_or_else(|| ApiError::not_found(format!("no recording {id}")))
}

async fn list_recordings(State(app): State<Arc<App>>) -> ApiResult<Json<Vec<Recording>>> {
    Ok(Json(
        app.store.recordings()?.into_iter().map(|r| r.public).collect(),
    ))
}

async fn start_recording(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    BodyBytes(body): BodyBytes,
) -> ApiResult<(StatusCode, Json<Recording>)> {
    let body: StartRecording = optional_json(&body)?;
    let name = body
        .name
        .unwrap_or_else(|| format!("teach {}", super::store::now() as u64));
    check_name(&name)?;
    let refused = |e: anyhow::Error| match e.downcast_ref::<super::store::StoreError>() {
        Some(s) if s.is_disk_full() => ApiError::new(StatusCode::INSUFFICIENT_STORAGE, format!("{e:#}")),
        Some(super::store::StoreError::Gone { .. }) => {
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, format!("{e:#}"))
        }
        _ => ApiError::conflict(format!("{e:#}")),
    };
    // A refused start leaves the lease as it was.
    app.recorder
        .can_start(&app.store, &app.robot, app.min_free_bytes)
        .map_err(refused)?;
    app.control.authorize(&client, Instant::now())?;
    let hub = app.hub.clone();
    let setup = super::recorder::RecordingSetup {
        settings: app.settings.clone(),
        min_free_bytes: app.min_free_bytes,
        events: Box::new(move |level, m| hub.event(level, m)),
    };
    let id = app
        .recorder
        .start(app.store.clone(), app.robot.clone(), setup, &name)
        .map_err(refused)?;
    app.hub.event(
        "info",
        format!("recording {id} started by {}", app.control.name_of(&client)),
    );
    Ok((StatusCode::CREATED, Json(recording_or_404(&app, id)?.public)))
}

fn check_name(name: &str) -> ApiResult<()> {
    if name.trim().is_empty() || name.chars().count() > 120 || name.chars().any(char::is_control) {
        return Err(ApiError::bad_request(
            "name must be 1 to 120 printable characters",
        ));
    }
    Ok(())
}

async fn get_recording(State(app): State<Arc<App>>, ApiPath(id): ApiPath<i64>) -> ApiResult<Json<Recording>> {
    Ok(Json(recording_or_404(&app, id)?.public))
}

async fn stop_recording(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Recording>> {
    let row = recording_or_404(&app, id)?;
    if app.recorder.active_id() != Some(id) {
        return Err(ApiError::conflict(format!(
            "recording {id} is not running ({})",
            row.public.state
        )));
    }
    app.control.authorize(&client, Instant::now())?;
    let stopped = app
        .recorder
        .stop(&app.store)
        .await
        .map_err(|e| ApiError::internal(format!("{e:#}")))?;
    let row = recording_or_404(&app, id)?;
    app.hub.event(
        "info",
        format!(
            "recording {id} stopped: {} frames, {:.1} m",
            row.public.frames, row.public.route_length
        ),
    );
    if let Some((_, false)) = stopped {
        app.hub.event(
            "warn",
            format!(
                "recording {id}: the disk is full; its stop is kept in memory and written when space returns"
            ),
        );
    }
    Ok(Json(row.public))
}

async fn delete_recording(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    recording_or_404(&app, id)?;
    if app.recorder.active_id() == Some(id) {
        return Err(ApiError::conflict(format!(
            "recording {id} is running; stop it first"
        )));
    }
    app.control.authorize(&client, Instant::now())?;
    app.store.delete_recording(id)?;
    Ok(StatusCode::NO_CONTENT)
}

async fn recording_frames(
    State(app): State<Arc<App>>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Vec<RecordedFrame>>> {
    recording_or_404(&app, id)?;
    Ok(Json(app.store.frames(id)?))
}

async fn png_file(path: std::path::PathBuf, what: String) -> ApiResult<Response> {
    match tokio::fs::read(&path).await {
        Ok(bytes) => Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ApiError::not_found(what)),
        Err(e) => Err(ApiError::internal(format!("{}: {e}", path.display()))),
    }
}

async fn recording_frame_image(
    State(app): State<Arc<App>>,
    ApiPath((id, index)): ApiPath<(i64, u32)>,
) -> ApiResult<Response> {
    recording_or_404(&app, id)?;
    png_file(
        app.store.frame_image_path(id, index),
        format!("recording {id} has no frame {index}"),
    )
    .await
}

fn map_or_404(app: &App, id: i64) -> ApiResult<super::store::MapRow> {
    app.store
        .map(id)?
        .ok_or_else(|| ApiError::not_found(format!("no map {id}")))
}

async fn list_maps(State(app): State<Arc<App>>) -> ApiResult<Json<Vec<MapInfo>>> {
    Ok(Json(app.store.maps()?.into_iter().map(|m| m.public).collect()))
}

async fn build_map(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiJson(request): ApiJson<BuildMapRequest>,
) -> ApiResult<(StatusCode, Json<Job>)> {
    let recording = recording_or_404(&app, request.recording)?;
    if recording.public.state == "recording" {
        return Err(ApiError::conflict(format!(
            "recording {} is still running; stop it first",
            request.recording
        )));
    }
    if recording.public.frames < 2 {
        return Err(ApiError::bad_request(format!(
            "recording {} has {} frame(s); a map needs at least 2 (drive further while recording)",
            request.recording, recording.public.frames
        )));
    }
    let options = build_options(request.intra.as_deref(), request.subsample)
        .map_err(|e| ApiError::bad_request(format!("{e:#}")))?;
    let name = request
        .name
        .unwrap_or_else(|| format!("map of {}", recording.public.name));
    check_name(&name)?;
    app.control.authorize(&client, Instant::now())?;
    let job = app.store.create_job("build_map", request.recording)?;
    let cancel = app.jobs.register(job.id);
    let build = BuildRequest {
        recording,
        name,
        options,
    };
    let worker_app = app.clone();
    let started = job.clone();
    tokio::task::spawn_blocking(move || {
        let hub = worker_app.hub.clone();
        let publish = move |job: &Job| hub.job(job);
        let done = super::maps::run_build(
            &worker_app.store,
            &worker_app.scenes,
            worker_app.mast3r.as_deref(),
            build,
            started,
            &cancel,
            &publish,
        );
        worker_app.jobs.finish(done.id);
        let level = if done.state == "failed" { "error" } else { "info" };
        worker_app
            .hub
            .event(level, format!("job {}: {}", done.id, done.message));
    });
    Ok((StatusCode::ACCEPTED, Json(job)))
}

async fn get_map(State(app): State<Arc<App>>, ApiPath(id): ApiPath<i64>) -> ApiResult<Json<MapInfo>> {
    Ok(Json(map_or_404(&app, id)?.public))
}

async fn delete_map(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    map_or_404(&app, id)?;
    if app.navigator.is_running() && app.navigator.status().map == Some(id) {
        return Err(ApiError::conflict(format!(
            "map {id} is being navigated; stop navigation first"
        )));
    }
    app.control.authorize(&client, Instant::now())?;
    app.store.delete_map(id)?;
    Ok(StatusCode::NO_CONTENT)
}

async fn map_frame_image(
    State(app): State<Arc<App>>,
    ApiPath((id, index)): ApiPath<(i64, u32)>,
) -> ApiResult<Response> {
    let map = map_or_404(&app, id)?;
    let path = map
        .dir
        .join(mnav_bundle::FRAMES_FOLDER)
        .join(mnav_bundle::frame_image_name(index));
    png_file(path, format!("map {id} has no frame {index}")).await
}

/// Loads a map (blocking work: files and re-rendering) off the async threads.
async fn load_map(app: &Arc<App>, id: i64) -> ApiResult<LoadedMap> {
    let row = map_or_404(app, id)?;
    let worker = app.clone();
    tokio::task::spawn_blocking(move || LoadedMap::load(row, &worker.scenes))
        .await
        .map_err(ApiError::internal)?
        .map_err(|e| ApiError::conflict(format!("map {id} cannot be loaded: {e:#}")))
}

async fn list_goals(
    State(app): State<Arc<App>>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Vec<GoalInfo>>> {
    map_or_404(&app, id)?;
    Ok(Json(app.store.goals(Some(id))?))
}

async fn create_goal(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiPath(id): ApiPath<i64>,
    ApiJson(request): ApiJson<GoalRequest>,
) -> ApiResult<(StatusCode, Json<GoalInfo>)> {
    let row = map_or_404(&app, id)?;
    if request.frame >= row.public.frames {
        return Err(ApiError::bad_request(format!(
            "map {id} has frames 0 to {}; no frame {}",
            row.public.frames.saturating_sub(1),
            request.frame
        )));
    }
    let size = row.public.camera;
    if request.x >= size.width || request.y >= size.height {
        return Err(ApiError::bad_request(format!(
            "pixel ({}, {}) is outside the {}x{} frame",
            request.x, request.y, size.width, size.height
        )));
    }
    let name = request
        .name
        .clone()
        .unwrap_or_else(|| format!("goal in frame {}", request.frame));
    check_name(&name)?;
    app.control.authorize(&client, Instant::now())?;
    let loaded = load_map(&app, id).await?;
    let (goal, region) = loaded
        .goal_region(request.frame, request.x, request.y)
        .map_err(|e| ApiError::bad_request(format!("{e:#}")))?;
    let costs = loaded
        .map
        .plan(&goal, loaded.run().pointmaps.get(goal.frame as usize))
        .map_err(|e| ApiError::bad_request(format!("planning to the goal: {e}")))?;
    let info = GoalInfo {
        id: 0,
        map: id,
        name,
        frame: goal.frame,
        click: [request.x, request.y],
        pixels: goal.pixels.len() as u64,
        bbox: bbox(&goal.pixels),
        region: region.into(),
        reachable_nodes: costs.reachable_count() as u64,
        created_at: super::store::now(),
    };
    let store = app.store.clone();
    let info = tokio::task::spawn_blocking(move || {
        store.insert_goal(&info, |goal_id| {
            let path = store.goal_path(&row, goal_id);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
            }
            mnav_bundle::write_goal(&path, &goal).map_err(|e| e.to_string())
        })
    })
    .await
    .map_err(ApiError::internal)?
    .map_err(ApiError::internal)?;
    Ok((StatusCode::CREATED, Json(info)))
}

fn goal_or_404(app: &App, id: i64) -> ApiResult<GoalInfo> {
    app.store
        .goal(id)?
        .ok_or_else(|| ApiError::not_found(format!("no goal {id}")))
}

async fn get_goal(State(app): State<Arc<App>>, ApiPath(id): ApiPath<i64>) -> ApiResult<Json<GoalInfo>> {
    Ok(Json(goal_or_404(&app, id)?))
}

async fn delete_goal(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    goal_or_404(&app, id)?;
    app.control.authorize(&client, Instant::now())?;
    app.store.delete_goal(id)?;
    Ok(StatusCode::NO_CONTENT)
}

fn goal_region(app: &App, goal: &GoalInfo) -> ApiResult<(super::store::MapRow, mnav_core::Goal)> {
    let map = map_or_404(app, goal.map)?;
    let region = mnav_bundle::load_goal(&app.store.goal_path(&map, goal.id)).map_err(ApiError::internal)?;
    Ok((map, region))
}

async fn goal_mask(State(app): State<Arc<App>>, ApiPath(id): ApiPath<i64>) -> ApiResult<Response> {
    let goal = goal_or_404(&app, id)?;
    let (map, region) = goal_region(&app, &goal)?;
    let png = media::mask_png(map.public.camera.width, map.public.camera.height, &region.pixels)
        .map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

async fn list_jobs(State(app): State<Arc<App>>) -> ApiResult<Json<Vec<Job>>> {
    Ok(Json(app.store.jobs()?))
}

async fn get_job(State(app): State<Arc<App>>, ApiPath(id): ApiPath<i64>) -> ApiResult<Json<Job>> {
    Ok(Json(
        app.store
            .job(id)?
            .ok_or_else(|| ApiError::not_found(format!("no job {id}")))?,
    ))
}

async fn cancel_job(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<(StatusCode, Json<Job>)> {
    let job = app
        .store
        .job(id)?
        .ok_or_else(|| ApiError::not_found(format!("no job {id}")))?;
    app.control.authorize(&client, Instant::now())?;
    if !app.jobs.cancel(id) {
        return Err(ApiError::conflict(format!(
            "job {id} is not running ({})",
            job.state
        )));
    }
    Ok((StatusCode::ACCEPTED, Json(job)))
}

async fn navigation_status(State(app): State<Arc<App>>) -> Json<NavigationStatus> {
    Json(app.navigator.status())
}

async fn navigation_history(State(app): State<Arc<App>>) -> Json<Vec<CostSample>> {
    Json(app.navigator.history())
}

async fn start_navigation(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiJson(request): ApiJson<StartNavigation>,
) -> ApiResult<Json<NavigationStatus>> {
    let goal = goal_or_404(&app, request.goal)?;
    if app.control.estopped() {
        return Err(ApiError::conflict(
            "the emergency stop is engaged; release it first",
        ));
    }
    app.control.authorize(&client, Instant::now())?;
    let (_, region) = goal_region(&app, &goal)?;
    let loaded = load_map(&app, goal.map).await?;
    let hub = app.hub.clone();
    let events_hub = app.hub.clone();
    let run = NavRun {
        loaded,
        goal: region,
        goal_id: goal.id,
        goal_name: goal.name.clone(),
        settings: app.settings.clone(),
        robot: app.robot.clone(),
        control: app.control.clone(),
        mast3r: app.mast3r.clone(),
        compute: app.compute.clone(),
        publish_frame: Box::new(move |frame: NavFrame| {
            if hub.costmap.receiver_count() == 0 {
                return;
            }
            match media::costmap_png(&frame.costmap) {
                Ok((png, _)) => {
                    hub.costmap.send_replace(Some(Encoded {
                        message: BinaryKind::Costmap
                            .frame(frame.sequence, frame.captured_at, &png)
                            .into(),
                    }));
                }
                Err(e) => tracing::warn!("costmap PNG: {e}"),
            }
        }),
        events: Box::new(move |level, message| events_hub.event(level, message)),
    };
    let worker = app.clone();
    tokio::task::spawn_blocking(move || worker.navigator.start(run))
        .await
        .map_err(ApiError::internal)?
        .map_err(|e| ApiError::conflict(format!("{e:#}")))?;
    app.hub.event(
        "info",
        format!(
            "navigation to goal {} started by {}",
            goal.id,
            app.control.name_of(&client)
        ),
    );
    Ok(Json(app.navigator.status()))
}

async fn pause_resume(app: &Arc<App>, client: &str, paused: bool) -> ApiResult<Json<NavigationStatus>> {
    app.control.authorize(client, Instant::now())?;
    app.navigator
        .pause(paused)
        .map_err(|e| ApiError::conflict(format!("{e:#}")))?;
    if paused {
        app.control.clear_autonomy();
    }
    Ok(Json(app.navigator.status()))
}

async fn pause_navigation(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> ApiResult<Json<NavigationStatus>> {
    pause_resume(&app, &client, true).await
}

async fn resume_navigation(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> ApiResult<Json<NavigationStatus>> {
    pause_resume(&app, &client, false).await
}

async fn stop_navigation(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> ApiResult<Json<NavigationStatus>> {
    app.control.authorize(&client, Instant::now())?;
    let worker = app.clone();
    tokio::task::spawn_blocking(move || worker.navigator.stop())
        .await
        .map_err(ApiError::internal)?;
    app.control.clear_autonomy();
    Ok(Json(app.navigator.status()))
}

async fn get_settings(State(app): State<Arc<App>>) -> Json<Settings> {
    Json(app.settings())
}

/// Applies a patch after checking every field's range.
pub fn apply_settings(current: &Settings, patch: &SettingsPatch) -> Result<Settings, String> {
    fn range(name: &str, v: Option<f64>, lo: f64, hi: f64) -> Result<Option<f64>, String> {
        match v {
            Some(x) if !(x.is_finite() && x >= lo && x <= hi) => {
                Err(format!("{name} must be in {lo}..={hi}, got {x}"))
            }
            other => Ok(other),
        }
    }
    let mut s = current.clone();
    if let Some(v) = range("record_distance", patch.record_distance, 0.01, 10.0)? {
        s.record_distance = v;
    }
    if let Some(v) = range("record_angle_degrees", patch.record_angle_degrees, 1.0, 180.0)? {
        s.record_angle_degrees = v;
    }
    if let Some(v) = range("max_linear", patch.max_linear, 0.01, 2.0)? {
        s.max_linear = v;
    }
    if let Some(v) = range("max_angular", patch.max_angular, 0.01, 4.0)? {
        s.max_angular = v;
    }
    if let Some(v) = range("goal_tolerance", patch.goal_tolerance, 0.1, 5.0)? {
        s.goal_tolerance = v;
    }
    if let Some(v) = range("lease_timeout_seconds", patch.lease_timeout_seconds, 2.0, 3600.0)? {
        s.lease_timeout_seconds = v;
    }
    if let Some(c) = &patch.controller {
        if !["pixelreact", "analytic"].contains(&c.as_str()) {
            return Err(format!("controller must be pixelreact or analytic, got {c:?}"));
        }
        s.controller = c.clone();
    }
    Ok(s)
}

async fn put_settings(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiJson(patch): ApiJson<SettingsPatch>,
) -> ApiResult<Json<Settings>> {
    let next = apply_settings(&app.settings(), &patch).map_err(ApiError::bad_request)?;
    app.control.authorize(&client, Instant::now())?;
    app.store.put_settings(&next)?;
    app.control.set_limits(next.max_linear, next.max_angular);
    app.control
        .set_lease_timeout(std::time::Duration::from_secs_f64(next.lease_timeout_seconds));
    *app.settings.write().unwrap_or_else(|p| p.into_inner()) = next.clone();
    Ok(Json(next))
}

/// The simulator's ground truth, for the floor plan (404 for a real robot).
pub fn sim_pose(app: &App) -> Option<SimPose> {
    let sim = app.robot.sim.as_ref()?;
    let odometry = mnav_robot::link::RobotLink::odometry(app.robot.link.as_ref())?;
    let pose = sim.world_pose(odometry.pose());
    let start = sim.start();
    Some(SimPose {
        pose: [pose.x, pose.z, pose.yaw],
        start: [start.x, start.z, start.yaw],
        goal: app.navigator.goal_world(),
    })
}

async fn sim_pose_handler(State(app): State<Arc<App>>) -> ApiResult<Json<SimPose>> {
    match (&app.robot.sim, sim_pose(&app)) {
        (None, _) => Err(ApiError::not_found("the robot is not simulated")),
        (Some(_), None) => Err(ApiError::conflict("the simulated robot has not reported yet")),
        (Some(_), Some(p)) => Ok(Json(p)),
    }
}

async fn floorplan_info(State(app): State<Arc<App>>) -> ApiResult<Json<FloorPlanInfo>> {
    let sim = app
        .robot
        .sim
        .as_ref()
        .ok_or_else(|| ApiError::not_found("the robot is not simulated"))?;
    Ok(Json(sim.floorplan().0))
}

async fn floorplan_png(State(app): State<Arc<App>>) -> ApiResult<Response> {
    let sim = app
        .robot
        .sim
        .as_ref()
        .ok_or_else(|| ApiError::not_found("the robot is not simulated"))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], sim.floorplan().1.to_vec()).into_response())
}

async fn sim_reset(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    BodyBytes(body): BodyBytes,
) -> ApiResult<Json<ControlStatus>> {
    if app.robot.sim.is_none() {
        return Err(ApiError::not_found("the robot is not simulated"));
    }
    let request: SimReset = optional_json(&body)?;
    if let Some(p) = request.pose
        && p.iter().any(|v| !v.is_finite())
    {
        return Err(ApiError::bad_request(
            "pose must be three finite numbers [x, z, yaw]",
        ));
    }
    if app.recorder.active_id().is_some() {
        return Err(ApiError::conflict(
            "a recording is running; stop it before moving the robot",
        ));
    }
    app.control.authorize(&client, Instant::now())?;
    let worker = app.clone();
    tokio::task::spawn_blocking(move || {
        worker.navigator.stop();
        let pose = request
            .pose
            .map(|[x, z, yaw]| mnav_sim::render::Pose2 { x, z, yaw });
        match &worker.robot.sim {
            Some(sim) => sim.place(pose),
            None => Ok(()),
        }
    })
    .await
    .map_err(ApiError::internal)?
    .map_err(|e| ApiError::bad_request(format!("{e:#}")))?;
    Ok(Json(app.control.status(Instant::now())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use tower::ServiceExt;

    use crate::server::openapi::{Body as Doc, OPERATIONS};
    use crate::server::{App, ServeArgs};

    fn app(extra: &[&str]) -> (Arc<App>, tempfile::TempDir) {
        let data = tempfile::tempdir().unwrap();
        let mut args = vec![
            "mast3r-nav",
            "--port",
            "0",
            "--zenoh-port",
            "0",
            "--data",
            data.path().to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        (App::open(&ServeArgs::parse_from(args).unwrap()).unwrap(), data)
    }

    async fn send(
        app: &Arc<App>,
        method: &str,
        uri: &str,
        body: Option<&str>,
        headers: &[(&str, &str)],
    ) -> (StatusCode, Vec<u8>) {
        let mut request = Request::builder().method(method).uri(uri);
        for (n, v) in headers {
            request = request.header(*n, *v);
        }
        let body = match body {
            Some(b) => {
                request = request.header(header::CONTENT_TYPE, "application/json");
                Body::from(b.to_string())
            }
            None => Body::empty(),
        };
        let response = router(app.clone())
            .oneshot(request.body(body).unwrap())
            .await
            .unwrap();
        let status = response.status();
        let bytes = axum::body::to_bytes(response.into_body(), 1 << 24).await.unwrap();
        (status, bytes.to_vec())
    }

    fn error_body(bytes: &[u8]) -> ApiErrorBody {
        serde_json::from_slice(bytes)
            .unwrap_or_else(|e| panic!("not an error body ({e}): {}", String::from_utf8_lossy(bytes)))
    }

    /// The operation's path with its parameters filled in.
    fn fill(path: &str, value: &str) -> String {
        path.split('/')
            .map(|seg| if seg.starts_with('{') { value } else { seg })
            .collect::<Vec<_>>()
            .join("/")
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn every_documented_operation_is_routed() {
        let (app, _data) = app(&[]);
        for op in OPERATIONS {
            let uri = format!("/api/v1{}", fill(op.path, "1"));
            let (status, body) = send(&app, &op.method.to_uppercase(), &uri, None, &[]).await;
            let text = String::from_utf8_lossy(&body);
            assert!(
                status != StatusCode::METHOD_NOT_ALLOWED && !text.contains("no such endpoint"),
                "{} {uri}: {status} {text}",
                op.method
            );
        }
        let (status, body) = send(&app, "GET", "/api/v1/nope", None, &[]).await;
        assert_eq!(status, StatusCode::NOT_FOUND);
        assert_eq!(error_body(&body).error, "not_found");
        let (status, _) = send(&app, "DELETE", "/api/v1/health", None, &[]).await;
        assert_eq!(status, StatusCode::METHOD_NOT_ALLOWED);
        let doc = super::super::openapi::document();
        assert_eq!(doc["openapi"], "3.0.3");
        assert!(
            doc["components"]["schemas"]["NavigationStatus"].is_object(),
            "{doc}"
        );
        app.close().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn malformed_input_gets_a_reason_on_every_endpoint() {
        let (app, _data) = app(&[]);
        for op in OPERATIONS {
            let method = op.method.to_uppercase();
            if op.path.contains('{') {
                // Ids that are not numbers, and numbers that name nothing.
                let robots = op.path.starts_with("/robots");
                let (status, body) = send(
                    &app,
                    &method,
                    &format!("/api/v1{}", fill(op.path, "x%20y")),
                    None,
                    &[],
                )
                .await;
                let expected = if robots {
                    StatusCode::NOT_FOUND
                } else {
                    StatusCode::BAD_REQUEST
                };
                assert_eq!(
                    status,
                    expected,
                    "{method} {}: {}",
                    op.path,
                    String::from_utf8_lossy(&body)
                );
                assert!(!error_body(&body).reason.is_empty());
                if op.path != "/ws" {
                    let (status, body) = send(
                        &app,
                        &method,
                        &format!("/api/v1{}", fill(op.path, "987654")),
                        Some("{}"),
                        &[],
                    )
                    .await;
                    assert!(
                        matches!(status, StatusCode::NOT_FOUND | StatusCode::BAD_REQUEST),
                        "{method} {}: {status} {}",
                        op.path,
                        String::from_utf8_lossy(&body)
                    );
                }
            }
            if let Doc::Json(_) = op.request {
                let uri = format!("/api/v1{}", fill(op.path, "1"));
                for bad in ["{", "[1,2]", r#"{"linear":"fast"}"#, "null"] {
                    let (status, body) = send(&app, &method, &uri, Some(bad), &[]).await;
                    assert!(
                        status.is_client_error(),
                        "{method} {uri} with {bad}: {status} {}",
                        String::from_utf8_lossy(&body)
                    );
                    assert!(!error_body(&body).reason.is_empty());
                }
                let huge = format!("{{\"name\":\"{}\"}}", "x".repeat(MAX_BODY + 10));
                let (status, _) = send(&app, &method, &uri, Some(&huge), &[]).await;
                assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{method} {uri}");
            }
        }
        // Values out of range and unknown settings.
        for bad in [
            r#"{"max_linear":-1}"#,
            r#"{"controller":"magic"}"#,
            r#"{"speed":1}"#,
            r#"{"goal_tolerance":1e309}"#,
        ] {
            let (status, body) = send(&app, "PUT", "/api/v1/settings", Some(bad), &[]).await;
            assert_eq!(
                status,
                StatusCode::BAD_REQUEST,
                "{bad}: {}",
                String::from_utf8_lossy(&body)
            );
        }
        let (status, body) = send(
            &app,
            "POST",
            "/api/v1/teleop",
            Some(r#"{"linear":0.1,"angular":0}"#),
            &[("x-client-id", "bad id!")],
        )
        .await;
        assert_eq!(
            status,
            StatusCode::UNAUTHORIZED,
            "{}",
            String::from_utf8_lossy(&body)
        );
        let (status, _) = send(
            &app,
            "POST",
            "/api/v1/maps",
            Some(r#"{"recording":1,"intra":"cubes"}"#),
            &[],
        )
        .await;
        assert_eq!(status, StatusCode::NOT_FOUND, "no recording 1 yet");
        // The server is still up.
        let (status, _) = send(&app, "GET", "/api/v1/health", None, &[]).await;
        assert_eq!(status, StatusCode::OK);
        app.close().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn off_loopback_every_control_action_needs_the_token() {
        let token = "0123456789abcdef0123";
        let (app, _data) = app(&["--host", "0.0.0.0", "--token", token]);
        let (status, body) = send(&app, "GET", "/api/v1/health", None, &[]).await;
        assert_eq!(status, StatusCode::OK);
        assert!(String::from_utf8_lossy(&body).contains("\"token_required\":true"));
        let bearer = format!("Bearer {token}");
        for op in OPERATIONS.iter().filter(|o| o.control) {
            let uri = format!("/api/v1{}", fill(op.path, "1"));
            let method = op.method.to_uppercase();
            let (status, body) = send(&app, &method, &uri, Some("{}"), &[]).await;
            assert_eq!(status, StatusCode::UNAUTHORIZED, "{method} {uri}");
            assert_eq!(error_body(&body).error, "unauthorized");
            let (status, _) = send(
                &app,
                &method,
                &uri,
                Some("{}"),
                &[("authorization", "Bearer wrong-token-wrong-token")],
            )
            .await;
            assert_eq!(status, StatusCode::UNAUTHORIZED, "{method} {uri} wrong token");
            let (status, _) = send(&app, &method, &uri, Some("{}"), &[("authorization", &bearer)]).await;
            assert_ne!(status, StatusCode::UNAUTHORIZED, "{method} {uri} with the token");
        }
        app.close().await;
        let data = tempfile::tempdir().unwrap();
        let short = ServeArgs::parse_from([
            "mast3r-nav",
            "--zenoh-port",
            "0",
            "--token",
            "short",
            "--data",
            data.path().to_str().unwrap(),
        ])
        .unwrap();
        assert!(App::open(&short).unwrap_err().to_string().contains("16"));
        // Sixteen spaces are not a token either.
        let data = tempfile::tempdir().unwrap();
        let blank = ServeArgs::parse_from([
            "mast3r-nav",
            "--zenoh-port",
            "0",
            "--token",
            "                ",
            "--data",
            data.path().to_str().unwrap(),
        ])
        .unwrap();
        assert!(
            App::open(&blank)
                .unwrap_err()
                .to_string()
                .contains("without spaces")
        );
    }

    #[test]
    fn tokens_compare_exactly() {
        assert!(token_matches("abc", "abc"));
        assert!(!token_matches("abc", "abd"));
        assert!(!token_matches("abc", "abcd"));
        let mut headers = HeaderMap::new();
        headers.insert(header::AUTHORIZATION, "Bearer t0k".parse().unwrap());
        assert_eq!(request_token(&headers, None).as_deref(), Some("t0k"));
        assert_eq!(
            request_token(&HeaderMap::new(), Some("a=1&token=xyz")).as_deref(),
            Some("xyz")
        );
        // Percent-encoded, as browsers send it.
        assert_eq!(
            request_token(&HeaderMap::new(), Some("token=a%2Bb%20c")).as_deref(),
            Some("a+b c")
        );
        assert_eq!(request_token(&HeaderMap::new(), Some("a=1")), None);
    }

    #[test]
    fn settings_patches_are_range_checked() {
        let s = crate::server::default_settings();
        let patched = apply_settings(
            &s,
            &SettingsPatch {
                max_linear: Some(0.25),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(patched.max_linear, 0.25);
        assert_eq!(patched.max_angular, s.max_angular);
        assert!(
            apply_settings(
                &s,
                &SettingsPatch {
                    record_angle_degrees: Some(0.0),
                    ..Default::default()
                }
            )
            .is_err()
        );
        assert!(
            apply_settings(
                &s,
                &SettingsPatch {
                    max_angular: Some(f64::NAN),
                    ..Default::default()
                }
            )
            .is_err()
        );
    }
}
