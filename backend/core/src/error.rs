//! The one error type of this crate.

use std::path::PathBuf;

/// Everything that can go wrong while building, planning on, or storing a pixel map.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error("a teach run needs at least one frame")]
    NoFrames,
    #[error("pointmap of {width}x{height} needs {} points, found {found}", *width as usize * *height as usize)]
    PointmapSize { width: u32, height: u32, found: usize },
    #[error("frame {frame}: pointmap size differs from frame 0")]
    MixedImageSizes { frame: u32 },
    #[error("{expected} frames but {found} confidence images")]
    ConfidenceCount { expected: usize, found: usize },
    #[error("frame {frame}: confidence image size differs from its pointmap")]
    ConfidenceSize { frame: u32 },
    #[error("matches {frame_a}->{frame_b}: frames must be distinct and below the frame count {frames}")]
    PairFrames { frame_a: u32, frame_b: u32, frames: u32 },
    #[error("matches {frame_a}->{frame_b}, row {row}: pixel outside the image")]
    MatchOutOfImage { frame_a: u32, frame_b: u32, row: usize },
    #[error("subsample factor must be at least 1")]
    ZeroSubsample,
    #[error("graph too large for 32-bit ids: {what} = {count}")]
    TooLarge { what: &'static str, count: usize },
    #[error("goal frame {frame} is not in the map ({frames} frames)")]
    GoalFrame { frame: u32, frames: u32 },
    #[error("goal region is empty")]
    EmptyGoal,
    #[error("goal pixel ({x}, {y}) is outside the {width}x{height} image")]
    GoalPixel { x: u32, y: u32, width: u32, height: u32 },
    #[error("goal region of frame {frame} has no valid 3D point and no graph node")]
    GoalWithoutGeometry { frame: u32 },
    #[error("goal frame {frame} has no graph nodes to attach the goal to")]
    GoalFrameWithoutNodes { frame: u32 },
    #[error("node costs are for {found} nodes but the map has {expected}")]
    CostCount { expected: usize, found: usize },
    #[error("query image is {query_width}x{query_height}, the map's images are {map_width}x{map_height}")]
    QuerySize {
        query_width: u32,
        query_height: u32,
        map_width: u32,
        map_height: u32,
    },
    #[error("query matches map frame {frame}, which is not in the map ({frames} frames)")]
    QueryFrame { frame: u32, frames: u32 },
    #[error("no submap frame has a matched pixel with a finite cost to the goal")]
    NoReachableReference,
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a MASt3R-Nav map file (bad magic)")]
    MapMagic { path: PathBuf },
    #[error("{path}: map file version {found} is not supported (this build reads version {supported})")]
    MapVersion {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    #[error("{path}: map file is truncated ({found} bytes, header says {expected})")]
    MapTruncated {
        path: PathBuf,
        found: u64,
        expected: u64,
    },
    #[error("{path}: map file is corrupted (checksum {found:08x}, expected {expected:08x})")]
    MapChecksum {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("{path}: map file is inconsistent: {reason}")]
    MapInvalid { path: PathBuf, reason: String },
}
