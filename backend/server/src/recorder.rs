//! Teach recording: while a recording runs, every camera frame that arrives after the robot has
//! moved [`Settings::record_distance`] or turned [`Settings::record_angle_degrees`] since the last
//! stored one is stored at once (PNG, then its row: see [`crate::store`]) with its odometry and, for
//! the simulator, its ground-truth pose.
//!
//! A recording refuses to start, and stops by itself with a note saying why, when what it would
//! store cannot be trusted or kept: a second publisher on one of the robot's topics (two robots'
//! frames would interleave), a disk below the free-space margin or full, or a data folder that has
//! gone. Stopping always stops (see [`Store::stop_recording`]).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use mnav_protocol::api::{ImageSize, RecordedFrame, Settings};
use mnav_robot::link::{CameraFrame, OdometryReading, RobotLink, ZenohRobotLink};
use mnav_robot::sim_node::ground_truth_pose;
use nalgebra::Isometry2;
use tokio::sync::watch;

use crate::robot::RobotHub;
use crate::store::{SimRecordingInfo, Store, StoredIntrinsics};

/// How long to wait for the odometry of a frame's instant before using the newest one.
const ODOMETRY_WAIT: Duration = Duration::from_millis(60);

/// The newest frame and the odometry of its instant: the first odometry stamped at or after the
/// frame (robots publish both per step), or the newest after [`ODOMETRY_WAIT`].
pub async fn frame_with_odometry(link: &ZenohRobotLink) -> Option<(Arc<CameraFrame>, OdometryReading)> {
    let frame = link.latest_frame().ok().flatten()?;
    let wanted = frame.header.stamp.as_nanoseconds();
    let deadline = Instant::now() + ODOMETRY_WAIT;
    loop {
        let odometry = link.odometry();
        match odometry {
            Some(o) if o.odometry.header.stamp.as_nanoseconds() >= wanted => return Some((frame, o)),
            Some(o) if Instant::now() >= deadline => return Some((frame, o)),
            None if Instant::now() >= deadline => return None,
            _ => tokio::time::sleep(Duration::from_millis(2)).await,
        }
    }
}

/// Whether the robot moved far enough from `last` (odometry) to store a frame.
pub fn should_store(last: Option<&Isometry2<f64>>, pose: &Isometry2<f64>, settings: &Settings) -> bool {
    let Some(last) = last else {
        return true;
    };
    let moved = (pose.translation.vector - last.translation.vector).norm();
    let turned = last.rotation.angle_to(&pose.rotation).abs();
    moved >= settings.record_distance || turned >= settings.record_angle_degrees.to_radians()
}

struct Active {
    id: i64,
    stop: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

type Slot = Arc<Mutex<Option<Active>>>;

/// Where a recording reports (level, message).
pub type EventSink = Box<dyn Fn(&str, String) + Send + Sync>;

/// The one recording that may run at a time.
#[derive(Default)]
pub struct Recorder {
    active: Slot,
}

impl std::fmt::Debug for RecordingSetup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingSetup")
            .field("min_free_bytes", &self.min_free_bytes)
            .finish()
    }
}

/// What a recording needs besides the store and the robot.
pub struct RecordingSetup {
    pub settings: Arc<std::sync::RwLock<Settings>>,
    /// Bytes that must stay free on the data folder's disk.
    pub min_free_bytes: u64,
    /// Warnings and errors for the operators.
    pub events: EventSink,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("active", &self.active_id())
            .finish()
    }
}

impl Recorder {
    fn active(&self) -> std::sync::MutexGuard<'_, Option<Active>> {
        lock_slot(&self.active)
    }

    pub fn active_id(&self) -> Option<i64> {
        self.active().as_ref().map(|a| a.id)
    }

    /// Starts recording; the settings are read for every frame so changes apply at once.
    pub fn start(
        &self,
        store: Arc<Store>,
        robot: Arc<RobotHub>,
        setup: RecordingSetup,
        name: &str,
    ) -> Result<i64> {
        let mut active = self.active();
        Self::check(active.as_ref(), &store, &robot, setup.min_free_bytes)?;
        let sim = robot.sim.as_ref().map(|s| SimRecordingInfo {
            scene: s.source.clone(),
            hfov_degrees: s.camera.hfov_degrees,
            camera_height: s.camera.mount_height,
        });
        let id = store
            .create_recording(name, sim.as_ref())
            .context("creating the recording")?;
        let (stop, stopped) = watch::channel(false);
        let task = tokio::spawn(record(id, store, robot, setup, stopped, self.active.clone()));
        *active = Some(Active { id, stop, task });
        Ok(id)
    }

    /// Whether a recording could start now (nothing running, one publisher per topic, space).
    pub fn can_start(&self, store: &Store, robot: &RobotHub, min_free_bytes: u64) -> Result<()> {
        Self::check(self.active().as_ref(), store, robot, min_free_bytes)
    }

    fn check(active: Option<&Active>, store: &Store, robot: &RobotHub, min_free_bytes: u64) -> Result<()> {
        if let Some(a) = active {
            bail!("recording {} is running; stop it first", a.id);
        }
        if let Some(conflict) = robot.conflict() {
            bail!("{conflict}; recording refused until it ends");
        }
        store
            .require_free(min_free_bytes, "starting a recording")
            .map_err(anyhow::Error::new)
    }

    /// Stops the running recording (waiting for the frame in flight to be stored). The recording
    /// ends even when its row cannot be written; `Ok(Some((id, false)))` says the stop waits in
    /// memory for the disk.
    pub async fn stop(&self, store: &Store) -> Result<Option<(i64, bool)>> {
        let Some(active) = self.active().take() else {
            return Ok(None);
        };
        // The receiver may be gone if the task ended by itself; nothing to signal then.
        let _ = active.stop.send(true);
        if let Err(e) = active.task.await {
            tracing::warn!("recording {}: the recording task failed: {e}", active.id);
        }
        let written = store
            .stop_recording(active.id, None)
            .context("stopping the recording")?;
        Ok(Some((active.id, written)))
    }
}

fn lock_slot(slot: &Slot) -> std::sync::MutexGuard<'_, Option<Active>> {
    slot.lock().unwrap_or_else(|p| p.into_inner())
}

/// Ends recording `id` from inside its own task, with `note` saying why.
fn stop_by_itself(id: i64, store: &Store, slot: &Slot, setup: &RecordingSetup, note: String) {
    {
        let mut active = lock_slot(slot);
        if active.as_ref().is_some_and(|a| a.id == id) {
            // The handle is this task's own: dropping it detaches nothing that still runs.
            *active = None;
        }
    }
    (setup.events)("error", format!("recording {id} stopped: {note}"));
    if let Err(e) = store.stop_recording(id, Some(&note)) {
        (setup.events)("error", format!("recording {id}: {e}"));
    }
}

async fn record(
    id: i64,
    store: Arc<Store>,
    robot: Arc<RobotHub>,
    setup: RecordingSetup,
    mut stopped: watch::Receiver<bool>,
    slot: Slot,
) {
    let events = |m: String| (setup.events)("warn", m);
    let mut updates = robot.link.frame_updates();
    let mut last: Option<Isometry2<f64>> = None;
    let mut size: Option<ImageSize> = None;
    let mut index = 0u32;
    loop {
        tokio::select! {
            changed = updates.changed() => if changed.is_err() { break },
            _ = stopped.changed() => break,
        }
        if let Some(conflict) = robot.conflict() {
            return stop_by_itself(id, &store, &slot, &setup, conflict);
        }
        if let Err(e) = store.require_free(setup.min_free_bytes / 4, "storing frames") {
            return stop_by_itself(id, &store, &slot, &setup, e.to_string());
        }
        let Some((frame, odometry)) = frame_with_odometry(&robot.link).await else {
            continue;
        };
        let pose = odometry.pose();
        let current = setup
            .settings
            .read()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone());
        if !should_store(last.as_ref(), &pose, &current) {
            continue;
        }
        let frame_size = ImageSize {
            width: frame.width,
            height: frame.height,
        };
        match size {
            None => {
                let intrinsics = frame.intrinsics.map(|k| StoredIntrinsics {
                    fx: k.fx,
                    fy: k.fy,
                    cx: k.cx,
                    cy: k.cy,
                });
                if let Err(e) = store.set_recording_camera(id, frame_size, intrinsics) {
                    events(format!("recording {id}: {e}"));
                    continue;
                }
                size = Some(frame_size);
            }
            Some(s) if s != frame_size => {
                events(format!(
                    "recording {id}: the camera changed size ({}x{} → {}x{}); frame skipped",
                    s.width, s.height, frame_size.width, frame_size.height
                ));
                continue;
            }
            Some(_) => {}
        }
        let row = RecordedFrame {
            index,
            stamp: frame.header.stamp.as_seconds(),
            odometry: [pose.translation.x, pose.translation.y, pose.rotation.angle()],
            // The simulator's truth for the frame itself (it publishes one per frame, stamped
            // alike); from odometry only if that message was lost.
            world: robot.sim.as_ref().map(|s| {
                let p = frame
                    .ground_truth
                    .as_ref()
                    .map_or_else(|| s.world_pose(&pose), ground_truth_pose);
                [p.x, p.z, p.yaw]
            }),
        };
        let writer = store.clone();
        let written = tokio::task::spawn_blocking(move || {
            writer.add_frame(id, &row, &frame.rgb, frame_size, frame.depth.as_deref())
        })
        .await;
        match written {
            Ok(Ok(())) => {
                index += 1;
                last = Some(pose);
            }
            Ok(Err(e)) if e.is_disk_full() || matches!(e, crate::store::StoreError::Gone { .. }) => {
                return stop_by_itself(
                    id,
                    &store,
                    &slot,
                    &setup,
                    format!("frame {index} not stored: {e}"),
                );
            }
            Ok(Err(e)) => match store.check_present() {
                Err(gone) => return stop_by_itself(id, &store, &slot, &setup, gone.to_string()),
                Ok(()) => events(format!("recording {id}: frame {index} not stored: {e}")),
            },
            Err(e) => events(format!("recording {id}: frame {index} not stored: {e}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> Settings {
        crate::default_settings()
    }

    fn pose(x: f64, y: f64, yaw: f64) -> Isometry2<f64> {
        Isometry2::new(nalgebra::Vector2::new(x, y), yaw)
    }

    #[test]
    fn frames_are_stored_every_step_of_distance_or_angle() {
        let s = settings();
        let origin = Isometry2::identity();
        assert!(should_store(None, &origin, &s));
        assert!(!should_store(Some(&origin), &pose(0.1, 0.1, 0.1), &s));
        assert!(should_store(
            Some(&origin),
            &pose(s.record_distance, 0.0, 0.0),
            &s
        ));
        let turn = s.record_angle_degrees.to_radians();
        assert!(should_store(
            Some(&pose(0.0, 0.0, 3.1)),
            &pose(0.0, 0.0, 3.1 + turn + 0.01 - std::f64::consts::TAU),
            &s
        ));
        assert!(
            !should_store(Some(&pose(0.0, 0.0, 3.1)), &pose(0.0, 0.0, -3.1), &s),
            "wraps at ±π"
        );
    }
}
