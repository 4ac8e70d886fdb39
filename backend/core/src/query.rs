//! One query image at repeat time: its pointmap and its matches to submap frames.

use crate::costmap::{MinPlusBackend, QueryCostmap};
use crate::error::CoreError;
use crate::geometry::{Pixel, Pointmap};
use crate::graph::PixelMap;
use crate::plan::NodeCosts;
use crate::verify::VerifyOptions;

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

    /// The WayPixel costmap of the query through its references (Eqs. 3–5), every localiser's
    /// common tail: the matches are verified against their map frames first when `verify` is
    /// given (wrong matches onto low-cost pixels would give whole regions of the view costs near
    /// zero, as Eq. 5 takes the least). `frames` are the pointmaps of the map's frames (by frame
    /// index). Returns the costmap and the query's pointmap.
    pub fn costmap(
        self,
        map: &PixelMap,
        frames: &[Pointmap],
        costs: &NodeCosts,
        verify: Option<&VerifyOptions>,
        backend: &dyn MinPlusBackend,
    ) -> Result<(QueryCostmap, Pointmap), CoreError> {
        let mut pointmaps = Vec::with_capacity(self.references.len());
        for r in &self.references {
            pointmaps.push(frames.get(r.frame as usize).ok_or(CoreError::QueryFrame {
                frame: r.frame,
                frames: frames.len() as u32,
            })?);
        }
        let query = match verify {
            Some(options) => self.verified(&pointmaps, options),
            None => self,
        };
        let result = map.query_costmap_with(&query, &pointmaps, costs, backend)?;
        Ok((result, query.pointmap))
    }
}
