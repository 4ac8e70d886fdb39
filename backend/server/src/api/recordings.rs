//! Teach recordings: start, stop, list, frames and their images, delete.

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use mnav_protocol::api::*;

use super::error::*;
use super::extract::*;
use crate::App;

pub(super) fn recording_or_404(app: &App, id: i64) -> ApiResult<crate::store::RecordingRow> {
    app.store
        .recording(id)?
        .ok_or_else(|| ApiError::not_found(format!("no recording {id}")))
}

pub(super) async fn list_recordings(State(app): State<Arc<App>>) -> ApiResult<Json<Vec<Recording>>> {
    Ok(Json(
        app.store.recordings()?.into_iter().map(|r| r.public).collect(),
    ))
}

pub(super) async fn start_recording(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    BodyBytes(body): BodyBytes,
) -> ApiResult<(StatusCode, Json<Recording>)> {
    let body: StartRecording = optional_json(&body)?;
    let name = body
        .name
        .unwrap_or_else(|| format!("teach {}", crate::store::now() as u64));
    check_name(&name)?;
    let refused = |e: anyhow::Error| match e.downcast_ref::<crate::store::StoreError>() {
        Some(s) if s.is_disk_full() => ApiError::new(StatusCode::INSUFFICIENT_STORAGE, format!("{e:#}")),
        Some(crate::store::StoreError::Gone { .. }) => {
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
    let setup = crate::recorder::RecordingSetup {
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

pub(super) fn check_name(name: &str) -> ApiResult<()> {
    if name.trim().is_empty() || name.chars().count() > 120 || name.chars().any(char::is_control) {
        return Err(ApiError::bad_request(
            "name must be 1 to 120 printable characters",
        ));
    }
    Ok(())
}

pub(super) async fn get_recording(
    State(app): State<Arc<App>>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Recording>> {
    Ok(Json(recording_or_404(&app, id)?.public))
}

pub(super) async fn stop_recording(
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

pub(super) async fn delete_recording(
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

pub(super) async fn recording_frames(
    State(app): State<Arc<App>>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Vec<RecordedFrame>>> {
    recording_or_404(&app, id)?;
    Ok(Json(app.store.frames(id)?))
}

pub(super) async fn png_file(path: std::path::PathBuf, what: String) -> ApiResult<Response> {
    match tokio::fs::read(&path).await {
        Ok(bytes) => Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ApiError::not_found(what)),
        Err(e) => Err(ApiError::internal(format!("{}: {e}", path.display()))),
    }
}

pub(super) async fn recording_frame_image(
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
