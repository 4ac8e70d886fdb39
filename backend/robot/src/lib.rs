//! The robot link: robots reach MASt3R-Nav over eclipse-zenoh on their standard ROS 2 topics, the way
//! ROS 2 robots already speak it (rmw_zenoh, or zenoh-bridge-ros2dds in front of DDS), so a ROS 2
//! robot connects with no code of ours on it. The simulator is a robot like any other.
//!
//! - [`msgs`] and [`cdr`]: the ROS 2 messages (`Twist`, `TwistStamped`, `Odometry`, `Image`,
//!   `CompressedImage`, `CameraInfo`, `Header`, …) and their CDR wire format.
//! - [`keys`]: topic names and key expressions in both styles, [`keys::KeyStyle::Bridge`] (topic
//!   name without the leading `/`, the default) and [`keys::KeyStyle::Rmw`] (`<domain>/<topic>/<dds
//!   type>/<type hash>`); [`type_hash`] computes the REP 2016 type hashes; [`rmw`] holds rmw_zenoh's
//!   sample attachment and liveliness tokens.
//! - [`config::ZenohOptions`]: the session's zenoh configuration; by default peer mode, no
//!   multicast, a rendezvous on `tcp/127.0.0.1:7447`, nothing leaving the machine.
//! - [`link::RobotLink`], implemented by [`link::ZenohRobotLink`]: what the server uses (newest
//!   camera frame with intrinsics, odometry, velocity commands, topic freshness).
//! - [`sim_node::SimRobotNode`]: the simulator publishing as a robot, on any session.
//!
//! Everything can share one session: the server's link and an in-process simulated robot, here.
//!
//! ```
//! use std::time::Duration;
//! use mnav_robot::{config::ZenohOptions, link::*, sim_node::*};
//! use mnav_sim::{SceneSource, realtime::{RealTimeConfig, RealTimeRobot}, render::CameraSpec,
//!                robot::RobotSpec, route::default_start};
//!
//! let (session, _endpoints) = mnav_robot::open_session(&ZenohOptions::isolated())?;
//! let scene = "procedural:1:small".parse::<SceneSource>()?.build()?;
//! let spec = RobotSpec::default();
//! let start = default_start(&scene, &spec).expect("a free start");
//! let camera = CameraSpec { width: 64, height: 48, ..CameraSpec::default() };
//! let robot = RealTimeRobot::new(scene, spec, camera, RealTimeConfig::default(), start, 0.0);
//! let sim = SimRobotNode::spawn(&session, robot, SimRobotOptions::default())?;
//!
//! let link = ZenohRobotLink::open(&session, LinkOptions::default())?;
//! link.send_velocity(VelocityCommand { linear: 0.2, angular: 0.0 })?;
//! let frame = link.wait_for_frame(0, Duration::from_secs(10))?.expect("a frame within 10 s");
//! assert_eq!((frame.width, frame.height), (64, 48));
//! assert!(frame.intrinsics.is_some());
//! sim.shutdown()?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod cdr;
pub mod config;
pub mod depth;
pub mod keys;
pub mod link;
pub mod msgs;
pub mod node;
pub mod rmw;
pub mod sim_node;
pub mod type_hash;

use zenoh::Wait;

use crate::cdr::CdrError;
use crate::config::{ConfigError, Endpoints, ZenohOptions};
use crate::keys::NameError;

/// Errors of the robot link.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("zenoh: {what}: {source}")]
    Zenoh {
        what: String,
        #[source]
        source: zenoh::Error,
    },
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Name(#[from] NameError),
    #[error("{topic}: cannot encode the message: {source}")]
    Encode {
        topic: String,
        #[source]
        source: CdrError,
    },
    #[error("{topic}: {reason}")]
    Image { topic: String, reason: String },
    #[error("{0}")]
    Thread(String),
}

/// Opens a zenoh session with `options`, and says which endpoints it listens on and connects to.
/// If the default rendezvous port was free when probed but another process took it before zenoh
/// could listen, the session connects to it instead.
pub fn open_session(options: &ZenohOptions) -> Result<(zenoh::Session, Endpoints), RobotError> {
    let config = options.build()?;
    let endpoints = configured_endpoints(&config);
    let auto = options.config_file.is_none()
        && options.listen.is_empty()
        && options.connect.is_empty()
        && options.router.is_none()
        && options.port != 0;
    let opening = |source| RobotError::Zenoh {
        what: "opening a session".into(),
        source,
    };
    match zenoh::open(config).wait() {
        Ok(session) => Ok((session, endpoints)),
        Err(first) if auto && !endpoints.listen.is_empty() => {
            tracing::debug!("listening on the rendezvous port failed ({first}); connecting to it instead");
            let fallback = options.endpoints(false);
            let session = zenoh::open(options.build_with(&fallback)?)
                .wait()
                .map_err(opening)?;
            Ok((session, fallback))
        }
        Err(source) => Err(opening(source)),
    }
}

/// The endpoints a configuration lists (whatever their source: defaults, flags or a file).
fn configured_endpoints(config: &zenoh::Config) -> Endpoints {
    let read = |key: &str| -> Vec<String> {
        let json = config.get_json(key).unwrap_or_default();
        match serde_json::from_str::<serde_json::Value>(&json) {
            // Mode-dependent values come as {"router": [...], "peer": [...], ...}; list them all.
            Ok(serde_json::Value::Object(by_mode)) => {
                let mut all: Vec<String> = by_mode
                    .values()
                    .filter_map(|v| serde_json::from_value::<Vec<String>>(v.clone()).ok())
                    .flatten()
                    .collect();
                all.sort();
                all.dedup();
                all
            }
            Ok(list) => serde_json::from_value(list).unwrap_or_default(),
            Err(_) => Vec::new(),
        }
    };
    Endpoints {
        listen: read("listen/endpoints"),
        connect: read("connect/endpoints"),
    }
}

/// Nanoseconds since the Unix epoch on the wall clock (0 if the clock is before 1970).
pub fn wall_clock_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}
