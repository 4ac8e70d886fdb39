//! The navigation loop: start, pause, resume, stop, status and its cost history.

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use mnav_protocol::api::*;

use super::error::*;
use super::extract::*;
use super::goals::{goal_or_404, goal_region};
use super::maps::load_map;
use crate::nav::{NavFrame, NavRun};
use crate::{App, Encoded, media};

pub(super) async fn navigation_status(State(app): State<Arc<App>>) -> Json<NavigationStatus> {
    Json(app.navigator.status())
}

pub(super) async fn navigation_history(State(app): State<Arc<App>>) -> Json<Vec<CostSample>> {
    Json(app.navigator.history())
}

pub(super) async fn start_navigation(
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

pub(super) async fn pause_resume(
    app: &Arc<App>,
    client: &str,
    paused: bool,
) -> ApiResult<Json<NavigationStatus>> {
    app.control.authorize(client, Instant::now())?;
    app.navigator
        .pause(paused)
        .map_err(|e| ApiError::conflict(format!("{e:#}")))?;
    if paused {
        app.control.clear_autonomy();
    }
    Ok(Json(app.navigator.status()))
}

pub(super) async fn pause_navigation(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> ApiResult<Json<NavigationStatus>> {
    pause_resume(&app, &client, true).await
}

pub(super) async fn resume_navigation(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> ApiResult<Json<NavigationStatus>> {
    pause_resume(&app, &client, false).await
}

pub(super) async fn stop_navigation(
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
