//! Driving: control status, the lease, teleop, the e-stop, and the settings.

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use mnav_protocol::api::*;

use super::error::*;
use super::extract::*;
use crate::App;

pub(super) async fn control_status(State(app): State<Arc<App>>) -> Json<ControlStatus> {
    Json(app.control.status(Instant::now()))
}

pub(super) async fn acquire_lease(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> ApiResult<Json<ControlStatus>> {
    app.control.authorize(&client, Instant::now())?;
    Ok(Json(app.control.status(Instant::now())))
}

pub(super) async fn release_lease(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
) -> Json<ControlStatus> {
    app.control.release(&client);
    Json(app.control.status(Instant::now()))
}

pub(super) async fn teleop(
    State(app): State<Arc<App>>,
    ClientId(client): ClientId,
    ApiJson(v): ApiJson<Velocity>,
) -> ApiResult<Json<ControlStatus>> {
    app.control.teleop(&client, v, Instant::now())?;
    Ok(Json(app.control.status(Instant::now())))
}

pub(super) async fn estop(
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

pub(super) async fn get_settings(State(app): State<Arc<App>>) -> Json<Settings> {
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
    if let Some(c) = patch.controller {
        s.controller = c;
    }
    if let Some(m) = patch.matcher {
        s.matcher = m;
    }
    Ok(s)
}

pub(super) async fn put_settings(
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
