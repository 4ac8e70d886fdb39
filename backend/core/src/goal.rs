//! The goal an operator picks: a region of pixels in one teach frame.

use crate::geometry::Pixel;

/// A goal object's pixels in one map frame (the clicked object's region).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Goal {
    pub frame: u32,
    pub pixels: Vec<Pixel>,
}
