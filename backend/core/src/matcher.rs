//! The interface every matcher offers the rest of the system (paper §III-A): the pointmap of one
//! image in its own camera frame, and the correspondences of a pair.
//!
//! Implementations: MASt3R (`mnav-matcher`) and the simulator's oracle (`mnav-sim`). The trait lives
//! here, with plain types, so that neither the planner nor the simulator depends on a network crate.

use crate::geometry::{Pixel, Pointmap};

/// One image's geometry as a matcher sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageGeometry {
    /// Points in the image's own camera frame.
    pub pointmap: Pointmap,
    /// Per-pixel confidence (≥ 1 in MASt3R's convention), row-major.
    pub confidence: Vec<f32>,
}

/// Correspondences of a pair of images: `(pixel in the first, pixel in the second)`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PairCorrespondences {
    pub matches: Vec<(Pixel, Pixel)>,
}

/// Something that turns images into pointmaps and correspondences.
pub trait Matcher {
    /// What an image is for this matcher (a prepared photo, a rendered frame with its pose, …).
    type Image;
    type Error: std::error::Error + Send + Sync + 'static;

    /// The image's pointmap in its own camera frame (MASt3R: the self-pair).
    fn geometry(&self, image: &Self::Image) -> Result<ImageGeometry, Self::Error>;

    /// Correspondences from `first` to `second`.
    fn correspondences(
        &self,
        first: &Self::Image,
        second: &Self::Image,
    ) -> Result<PairCorrespondences, Self::Error>;
}
