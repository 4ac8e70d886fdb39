//! The REST API under `/api/v1` (see [`crate::openapi`] for the document).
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
//!
//! This file is the router and the dashboard's files; the handlers live by resource:
//! [`control`] (status, lease, teleop, e-stop, settings), [`recordings`], [`maps`] (and their
//! jobs), [`goals`], [`navigation`], [`sim`]; [`error`] and [`extract`] are what they share.

mod control;
pub mod error;
pub mod extract;
mod goals;
mod maps;
mod navigation;
mod recordings;
pub mod sim;

use std::sync::Arc;

use axum::extract::State;
use axum::http::{Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use mnav_protocol::api::*;

pub use control::apply_settings;
pub use error::{ApiError, ApiResult, code, error_shape};
pub use extract::{
    ApiJson, ApiPath, BodyBytes, ClientId, MAX_BODY, check_token, request_token, token_matches,
};
pub use sim::sim_pose;

use self::control::*;
use self::goals::*;
use self::maps::*;
use self::navigation::*;
use self::recordings::*;
use self::sim::*;
use crate::App;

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
        .route("/ws", get(crate::ws::upgrade))
        .route("/meshcat", get(crate::meshcat::upgrade))
        .fallback(fallback)
        .layer(axum::middleware::from_fn_with_state(
            app.clone(),
            extract::require_token,
        ))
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
    Json(crate::openapi::document())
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

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use tower::ServiceExt;

    use crate::openapi::{Body as Doc, OPERATIONS};
    use crate::{App, ServeArgs};
    use axum::extract::Request;
    use axum::http::HeaderMap;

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
        let doc = crate::openapi::document();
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
            // A method of `eval`, but not one the navigation loop runs.
            r#"{"controller":"wayobject"}"#,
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
            if bad.contains("controller") {
                let reason = error_body(&body).reason;
                assert!(
                    reason.contains("pixelreact") && reason.contains("analytic"),
                    "the choices are named: {reason}"
                );
            }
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
        let s = crate::default_settings();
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
