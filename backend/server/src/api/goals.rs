//! Goals: a click in a map frame becomes the clicked object's region; list, mask, delete.

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use mnav_protocol::api::*;

use super::error::*;
use super::extract::*;
use super::maps::{load_map, map_or_404};
use super::recordings::check_name;
use crate::maps::bbox;
use crate::{App, media};

pub(super) async fn list_goals(
    State(app): State<Arc<App>>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Vec<GoalInfo>>> {
    map_or_404(&app, id)?;
    Ok(Json(app.store.goals(Some(id))?))
}

pub(super) async fn create_goal(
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
        created_at: crate::store::now(),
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

pub(super) fn goal_or_404(app: &App, id: i64) -> ApiResult<GoalInfo> {
    app.store
        .goal(id)?
        .ok_or_else(|| ApiError::not_found(format!("no goal {id}")))
}

pub(super) async fn get_goal(
    State(app): State<Arc<App>>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<GoalInfo>> {
    Ok(Json(goal_or_404(&app, id)?))
}

pub(super) async fn delete_goal(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    goal_or_404(&app, id)?;
    app.control.authorize(&client, Instant::now())?;
    app.store.delete_goal(id)?;
    Ok(StatusCode::NO_CONTENT)
}

pub(super) fn goal_region(app: &App, goal: &GoalInfo) -> ApiResult<(crate::store::MapRow, mnav_core::Goal)> {
    let map = map_or_404(app, goal.map)?;
    let region = mnav_bundle::load_goal(&app.store.goal_path(&map, goal.id)).map_err(ApiError::internal)?;
    Ok((map, region))
}

pub(super) async fn goal_mask(State(app): State<Arc<App>>, ApiPath(id): ApiPath<i64>) -> ApiResult<Response> {
    let goal = goal_or_404(&app, id)?;
    let (map, region) = goal_region(&app, &goal)?;
    let png = media::mask_png(map.public.camera.width, map.public.camera.height, &region.pixels)
        .map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}
