//! `mnav-nav`: the navigation agent, once, for every caller: the server's navigation loop,
//! `eval`, `sim episode`, `train data --policy` and `bench nav`.
//!
//! - [`Method`] names a way of driving (`pixelreact`, `wayobject`, `analytic`, `image-relative`,
//!   `labels`, `expert`) and is the one factory: [`Method::controller`] makes the controller of a
//!   simulated episode, [`Method::costmap_policy`] the policy of the per-frame [`Pipeline`].
//! - [`Localiser`] turns what the robot sees ([`Sight`]: a camera image, the simulator's
//!   ground-truth pose) into the WayPixel costmap of its view: [`OracleLocaliser`] (the simulator's
//!   oracle matcher) and [`mast3r::Mast3rLocaliser`] (MASt3R on the camera image).
//! - [`Pipeline`]: localiser → costmap → policy → stall recovery → [`Velocity`], one frame at a time.
//! - [`controllers`]: the learnt controller, the baselines and the recovery as
//!   [`mnav_sim::episode::Controller`]s.
//!
//! ```no_run
//! # fn run(nav: mnav_sim::navigation::NavigationMap, scene: std::sync::Arc<mnav_sim::scene::Scene>,
//! #        pose: mnav_sim::render::Pose2) -> Result<(), mnav_nav::NavError> {
//! use mnav_nav::{Method, OracleLocaliser, Pipeline, Sight};
//! let mut agent = Pipeline::new(Box::new(OracleLocaliser::new(nav, scene)), Method::PixelReact)?;
//! let sight = Sight { image: None, ground_truth: Some(pose) };
//! let step = agent.step(&sight, None, 10.0, 0.5);
//! println!("{:?} ({:?} m to go)", step.command, step.estimate);
//! # Ok(())
//! # }
//! ```

pub mod controllers;
mod error;
pub mod localiser;
pub mod mast3r;
pub mod method;
pub mod pipeline;
pub mod predictor;
pub mod rgbd;
pub mod weights;

pub use error::NavError;
pub use localiser::{CameraImage, Localised, Localiser, OracleLocaliser, Sight};
pub use method::{Episode, Method, MethodOptions, NetworkSize};
pub use mnav_protocol::api::Velocity;
pub use pipeline::{CostmapPolicy, Pipeline, Step};
pub use predictor::WaypointPredictor;
