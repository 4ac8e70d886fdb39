//! The one error type of this crate.

use std::path::PathBuf;

use crate::npy::NpyError;

/// Why a bundle, query or `.npy` file could not be read or written. Every message starts with the
/// file (or folder) it is about and then says which rule it breaks.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {reason}", path.display())]
    Image { path: PathBuf, reason: String },
    #[error("{}: missing; {rule}", path.display())]
    MissingFile { path: PathBuf, rule: String },
    #[error("{}: {source}", path.display())]
    Npy { path: PathBuf, source: NpyError },
    #[error("{}: expected {expected}, found {found}", path.display())]
    ArrayLayout {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: version {found} is not supported (this build reads version {supported})", path.display())]
    MetaVersion {
        path: PathBuf,
        found: String,
        supported: u32,
    },
    #[error("{}: {rule}", path.display())]
    InvalidValue { path: PathBuf, rule: String },
    #[error("{}: file name does not follow the pattern {pattern}", path.display())]
    UnexpectedFile { path: PathBuf, pattern: &'static str },
    #[error("{}: frame A ({frame_a}) must be below frame B ({frame_b})", path.display())]
    PairOrder {
        path: PathBuf,
        frame_a: u32,
        frame_b: u32,
    },
    #[error("{}: {what} ({frame}) must be below the frame count (meta.json: frames = {frames})", path.display())]
    FrameOutOfRange {
        path: PathBuf,
        what: &'static str,
        frame: u32,
        frames: u32,
    },
    #[error("{}: {location} = ({x}, {y}) is outside the {width}x{height} image", path.display())]
    PixelOutOfImage {
        path: PathBuf,
        location: String,
        x: i64,
        y: i64,
        width: u32,
        height: u32,
    },
    #[error(
        "{}: missing; confidences are optional, but conf/ must hold a file for every frame or for none \
         ({present} of {frames} present)",
        path.display()
    )]
    PartialConfidences {
        path: PathBuf,
        present: usize,
        frames: u32,
    },
    #[error("{}: no query found: expected query/pointmap.npy or pointmap.npy in this folder", path.display())]
    QueryNotFound { path: PathBuf },
    #[error("{}: refusing to write into a folder that is not empty", path.display())]
    FolderNotEmpty { path: PathBuf },
    #[error("{}: {source}", path.display())]
    InvalidRun {
        path: PathBuf,
        source: mnav_core::CoreError,
    },
}
