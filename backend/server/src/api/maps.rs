//! Maps and their build jobs: build, list, frames, delete, jobs.

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use mnav_protocol::api::*;

use super::error::*;
use super::extract::*;
use super::recordings::{check_name, png_file, recording_or_404};
use crate::App;
use crate::maps::{BuildRequest, LoadedMap, build_options};

pub(super) fn map_or_404(app: &App, id: i64) -> ApiResult<crate::store::MapRow> {
    app.store
        .map(id)?
        .ok_or_else(|| ApiError::not_found(format!("no map {id}")))
}

pub(super) async fn list_maps(State(app): State<Arc<App>>) -> ApiResult<Json<Vec<MapInfo>>> {
    Ok(Json(app.store.maps()?.into_iter().map(|m| m.public).collect()))
}

pub(super) async fn build_map(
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
    let matcher = request.matcher.unwrap_or(app.settings().matcher);
    let build = BuildRequest {
        recording,
        name,
        options,
        matcher,
    };
    let worker_app = app.clone();
    let started = job.clone();
    tokio::task::spawn_blocking(move || {
        let hub = worker_app.hub.clone();
        let publish = move |job: &Job| hub.job(job);
        let done = crate::maps::run_build(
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

pub(super) async fn get_map(
    State(app): State<Arc<App>>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<MapInfo>> {
    Ok(Json(map_or_404(&app, id)?.public))
}

pub(super) async fn delete_map(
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

pub(super) async fn map_frame_image(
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
pub(super) async fn load_map(app: &Arc<App>, id: i64) -> ApiResult<LoadedMap> {
    let row = map_or_404(app, id)?;
    let worker = app.clone();
    tokio::task::spawn_blocking(move || LoadedMap::load(row, &worker.scenes))
        .await
        .map_err(ApiError::internal)?
        .map_err(|e| ApiError::conflict(format!("map {id} cannot be loaded: {e:#}")))
}

pub(super) async fn list_jobs(State(app): State<Arc<App>>) -> ApiResult<Json<Vec<Job>>> {
    Ok(Json(app.store.jobs()?))
}

pub(super) async fn get_job(State(app): State<Arc<App>>, ApiPath(id): ApiPath<i64>) -> ApiResult<Json<Job>> {
    Ok(Json(
        app.store
            .job(id)?
            .ok_or_else(|| ApiError::not_found(format!("no job {id}")))?,
    ))
}

pub(super) async fn cancel_job(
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
