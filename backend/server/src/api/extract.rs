//! Request extractors whose rejections are [`ApiError`]s: JSON bodies (within [`MAX_BODY`] and
//! the body deadline), canonical path ids, the operator (`X-Client-Id`), and the token check.

use std::sync::Arc;

use axum::extract::rejection::PathRejection;
use axum::extract::{FromRequest, FromRequestParts, Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::*;
use crate::App;

/// Largest request body accepted (bytes).
pub const MAX_BODY: usize = 64 * 1024;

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
pub(super) fn optional_json<T: Default + serde::de::DeserializeOwned>(body: &[u8]) -> ApiResult<T> {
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
pub(super) fn canonical_number(text: &str) -> bool {
    !text.is_empty() && text.bytes().all(|b| b.is_ascii_digit()) && (text == "0" || !text.starts_with('0'))
}

pub(super) fn path_rejection(rejection: PathRejection) -> ApiError {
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
            None => Ok(Self(crate::control::ANONYMOUS.into())),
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
pub(super) async fn require_token(State(app): State<Arc<App>>, request: Request, next: Next) -> Response {
    let open = request.method() == Method::GET && request.uri().path() == "/health";
    if !open {
        let query_token = request_token(&HeaderMap::new(), request.uri().query());
        if let Err(e) = check_token(&app, request.headers(), query_token.as_deref()) {
            return e.into_response();
        }
    }
    next.run(request).await
}
