//! Pixel-relative topological map and planner (MASt3R-Nav, paper §III-B and §III-C).
mod error;
pub mod geometry;
pub mod goal;
pub mod query;

pub use error::CoreError;
pub use geometry::{ImageSize, PairMatches, Pixel, Point3, Pointmap, TeachRun};
pub use goal::Goal;
pub use query::{Query, ReferenceMatches};
