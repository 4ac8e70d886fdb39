//! What can go wrong in the navigation agent.

use mnav_control::TrainError;
use mnav_core::CoreError;
use mnav_matcher::{MatcherError, PreprocessError};
use mnav_sim::navigation::NavigationError;

use crate::method::{Method, NetworkSize};

/// Errors of the navigation agent.
#[derive(Debug, thiserror::Error)]
pub enum NavError {
    #[error("reading {path} (train weights with `mast3r-nav train fit`): {source}")]
    ReadWeights {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("no shipped {method} weights for the {network} network: pass --weights")]
    NoShippedWeights { method: Method, network: NetworkSize },
    #[error("{method} is not a learnt method: it has no weights")]
    NotLearnt { method: Method },
    #[error("loading the controller weights: {0}")]
    Weights(#[source] TrainError),
    #[error("the controller network: {0}")]
    Network(#[from] candle_core::Error),
    #[error("a WayObject network needs the view's object instances")]
    NeedsInstances,
    #[error("{method} {reason}")]
    Unsupported { method: Method, reason: &'static str },
    #[error("the localiser and what the robot sees do not go together: {0}")]
    Sight(&'static str),
    #[error(transparent)]
    Core(#[from] CoreError),
    #[error(transparent)]
    Map(#[from] NavigationError),
    #[error("the RGB-D matcher: {0}")]
    Rgbd(#[from] mnav_rgbd::RgbdError),
    #[error("MASt3R: {0}")]
    Mast3r(#[from] MatcherError),
    #[error("preparing an image for MASt3R: {0}")]
    Prepare(#[from] PreprocessError),
    #[error("reading {path}: {source}")]
    Read {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}
