//! PixelReact (paper §III-D): the learnt controller that reads a WayPixel costmap and predicts a
//! rollout of waypoints, plus what surrounds it.
//!
//! - [`encoding`]: costs → 0..100 goal-ness → 8 sinusoidal channels at 60×80 ([`encode_waypixel`]
//!   for dense WayPixel costmaps, [`encode_wayobject`] for object-level WayObject costmaps), exactly
//!   as the published ObjectReact / MASt3R-Nav code encodes them.
//! - [`network`]: [`PixelReactNet`], the published small-ResNet controller in candle
//!   ([`PixelReactConfig::published`], and a smaller variant for CPU training).
//! - [`follower`]: [`WaypointFollower`], rollout → (linear, angular) per step with limits and
//!   smoothing.
//! - [`recovery`]: [`StallRecovery`], backing up and turning away when odometry shows the robot
//!   pushing against something it was steered into.
//! - [`dataset`]: training [`Sample`]s and their checksummed shard format; [`train`]: the published
//!   loss, Adam with resumable state, safetensors weights ([`Trainer`], [`load_network`]).
//!
//! This crate does no I/O and knows nothing about robots' transports or HTTP.
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use mnav_control::{FollowerConfig, PixelReactConfig, PixelReactNet, WaypointFollower};
//!
//! let varmap = candle_nn::VarMap::new();
//! let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
//! let net = PixelReactNet::new(&PixelReactConfig::small(), vb)?;
//! let input = Tensor::zeros((1, 60, 80, 8), DType::F32, &Device::Cpu)?;
//! let rollout = net.forward_t(&input, false)?;
//! let waypoints: Vec<mnav_core::Waypoint> = rollout.waypoints.squeeze(0)?.to_vec2::<f32>()?
//!     .into_iter().map(|w| mnav_core::Waypoint::new(w[0], w[1], w[2], w[3])).collect();
//! let (_linear, _angular) = WaypointFollower::new(FollowerConfig::default()).command(&waypoints);
//! # Ok::<(), candle_core::Error>(())
//! ```

pub mod dataset;
pub mod encoding;
pub mod follower;
pub mod network;
pub mod ops;
pub mod recovery;
pub mod train;

pub use dataset::{CostInput, DatasetError, Sample, decode_shard, encode_shard};
pub use encoding::{
    EncodedCostmap, ObjectCost, encode_wayobject, encode_waypixel, normalize_costs, wayobject_goalness,
    waypixel_goalness,
};
pub use follower::{FollowerConfig, WaypointFollower};
pub use network::{
    EmbeddingContext, PixelReactConfig, PixelReactNet, Rollout, WAYPOINT_SPACING, WAYPOINTS, context_means,
};
pub use recovery::{RecoveryConfig, StallRecovery};
pub use train::{
    AdamConfig, CONTEXT_METADATA, TrainError, Trainer, average_weights, load_network, weights_context,
};
