//! Teach bundles and query folders on disk: numpy `.npy` files and small JSON files, read with every
//! rule of `shared/design/FORMATS.md` checked, and written so that any tool (a Python script running
//! MASt3R, our simulator, tests) can produce them.
//!
//! - [`load_teach_bundle`] reads a bundle folder into a [`TeachBundle`]: its [`BundleMeta`]
//!   (`meta.json`), the [`mnav_core::TeachRun`] (pointmaps, optional confidences, pairwise matches),
//!   the optional [`mnav_core::Goal`] and [`Intrinsics`]. [`write_teach_bundle`] writes one.
//! - [`load_query`] / [`write_query`] do the same for a query ([`mnav_core::Query`]).
//! - [`npy`] reads and writes `.npy` arrays (`float32`, `int32`, `uint8`), byte-identical to `np.save`.
//!
//! A file that breaks a rule is refused with a [`BundleError`] whose message names the file and the
//! rule, e.g. `…/matches/000003_000002.npy: frame A (3) must be below frame B (2)`; nothing is skipped
//! silently and nothing panics. Writes are atomic per file (temporary file, fsync, rename), and a
//! bundle's `meta.json` is written last.
//!
//! ```
//! use mnav_bundle::{load_teach_bundle, write_teach_bundle};
//! use mnav_core::{Goal, ImageSize, PairMatches, Pixel, Pointmap, TeachRun};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let size = ImageSize::new(2, 1);
//! let frame = Pointmap::new(size, vec![[0.0, 0.0, 1.0], [f32::NAN; 3]])?;
//! let run = TeachRun {
//!     pointmaps: vec![frame.clone(), frame],
//!     confidences: Vec::new(),
//!     pairs: vec![PairMatches { frame_a: 0, frame_b: 1, matches: vec![(Pixel::new(0, 0), Pixel::new(1, 0))] }],
//! };
//! let goal = Goal { frame: 1, pixels: vec![Pixel::new(1, 0)] };
//!
//! let dir = tempfile::tempdir()?;
//! write_teach_bundle(dir.path(), &run, Some(&goal), None)?;
//! let bundle = load_teach_bundle(dir.path())?;
//! assert_eq!(bundle.meta.frames, 2);
//! assert_eq!(bundle.run.pairs, run.pairs);
//! assert_eq!(bundle.goal, Some(goal));
//! # Ok(())
//! # }
//! ```

mod atomic;
mod error;
mod frames;
mod goal;
mod layout;
pub mod npy;
mod query;
mod teach;
#[cfg(test)]
mod test_support;

pub use error::BundleError;
pub use frames::{
    DEPTH_FOLDER, FRAMES_FOLDER, frame_image_name, read_depth_png, write_depth_png, write_frame_png,
};
pub use goal::{check_goal, load_goal, write_goal};
pub use layout::{
    CONFIDENCE_FOLDER, GOAL_FILE, MATCH_FOLDER, META_FILE, POINTMAP_FOLDER, QUERY_FOLDER,
    QUERY_POINTMAP_FILE, frame_file_name, pair_file_name,
};
pub use npy::{NpyError, write_npy_f32, write_npy_i32};
pub use query::{load_query, query_folder, write_query};
pub use teach::{
    BUNDLE_VERSION, BundleMeta, Intrinsics, TeachBundle, load_bundle_meta, load_frame_pointmap,
    load_teach_bundle, write_teach_bundle,
};
