//! The simulator's ground truth: the robot's pose, the floor plan, putting the robot back.

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use mnav_protocol::api::*;

use super::error::*;
use super::extract::*;
use crate::App;

/// The simulator's ground truth, for the floor plan (404 for a real robot).
pub fn sim_pose(app: &App) -> Option<SimPose> {
    let sim = app.robot.sim.as_ref()?;
    let odometry = mnav_robot::link::RobotLink::odometry(app.robot.link.as_ref())?;
    let pose = sim.world_pose(&odometry.pose());
    let start = sim.start();
    Some(SimPose {
        pose: [pose.x, pose.z, pose.yaw],
        start: [start.x, start.z, start.yaw],
        goal: app.navigator.goal_world(),
    })
}

pub(super) async fn sim_pose_handler(State(app): State<Arc<App>>) -> ApiResult<Json<SimPose>> {
    match (&app.robot.sim, sim_pose(&app)) {
        (None, _) => Err(ApiError::not_found("the robot is not simulated")),
        (Some(_), None) => Err(ApiError::conflict("the simulated robot has not reported yet")),
        (Some(_), Some(p)) => Ok(Json(p)),
    }
}

pub(super) async fn floorplan_info(State(app): State<Arc<App>>) -> ApiResult<Json<FloorPlanInfo>> {
    let sim = app
        .robot
        .sim
        .as_ref()
        .ok_or_else(|| ApiError::not_found("the robot is not simulated"))?;
    Ok(Json(sim.floorplan().0))
}

pub(super) async fn floorplan_png(State(app): State<Arc<App>>) -> ApiResult<Response> {
    let sim = app
        .robot
        .sim
        .as_ref()
        .ok_or_else(|| ApiError::not_found("the robot is not simulated"))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], sim.floorplan().1.to_vec()).into_response())
}

pub(super) async fn sim_reset(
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
