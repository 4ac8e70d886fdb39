//! One query image at repeat time: its pointmap and its matches to submap frames.

use crate::geometry::{Pixel, Pointmap};

/// Matches between the query image and one map frame: `(pixel in query, pixel in map frame)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReferenceMatches {
    pub frame: u32,
    pub matches: Vec<(Pixel, Pixel)>,
}

/// The query image's own pointmap and its matches against each frame of the submap.
#[derive(Debug, Clone)]
pub struct Query {
    pub pointmap: Pointmap,
    pub references: Vec<ReferenceMatches>,
}
