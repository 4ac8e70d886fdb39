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

impl Query {
    /// The query with the matches that fail [`crate::verify::verify_matches`] against their map
    /// frame's pointmap (`reference_pointmaps`, one per reference, in order) dropped.
    pub fn verified(
        mut self,
        reference_pointmaps: &[&Pointmap],
        options: &crate::verify::VerifyOptions,
    ) -> Query {
        for (reference, map_pointmap) in self.references.iter_mut().zip(reference_pointmaps) {
            crate::verify::retain_verified(&self.pointmap, map_pointmap, &mut reference.matches, options);
        }
        self
    }
}
