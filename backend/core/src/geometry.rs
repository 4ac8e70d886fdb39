//! Points, pointmaps and pixel addressing.

use crate::CoreError;

/// A 3D point in metres, in the camera frame of the image it came from (x right, y down, z forward).
pub type Point3 = [f32; 3];

/// Whether a pointmap entry is a usable 3D point: finite and in front of the camera.
#[inline]
pub fn is_valid_point(p: &Point3) -> bool {
    p[0].is_finite() && p[1].is_finite() && p[2].is_finite() && p[2] > 0.0
}

/// Euclidean distance, computed the same way everywhere so that fast paths and brute-force
/// references agree to the last bit.
#[inline]
pub fn distance(a: &Point3, b: &Point3) -> f32 {
    distance_squared(a, b).sqrt()
}

/// Squared Euclidean distance.
#[inline]
pub fn distance_squared(a: &Point3, b: &Point3) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// A pixel position (column `x`, row `y`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Pixel {
    pub x: u32,
    pub y: u32,
}

impl Pixel {
    pub const fn new(x: u32, y: u32) -> Self {
        Self { x, y }
    }
}

/// Width and height of every image of one teach run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSize {
    pub width: u32,
    pub height: u32,
}

impl ImageSize {
    pub const fn new(width: u32, height: u32) -> Self {
        Self { width, height }
    }

    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn contains(&self, p: Pixel) -> bool {
        p.x < self.width && p.y < self.height
    }

    /// Row-major index of a pixel; the caller has checked `contains`.
    #[inline]
    pub fn index(&self, p: Pixel) -> u32 {
        p.y * self.width + p.x
    }

    #[inline]
    pub fn pixel(&self, index: u32) -> Pixel {
        Pixel::new(index % self.width, index / self.width)
    }
}

/// Per-pixel 3D points of one image in its own camera frame, row-major. Invalid pixels hold NaN or
/// a point with z ≤ 0 (see [`is_valid_point`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Pointmap {
    size: ImageSize,
    points: Vec<Point3>,
}

impl Pointmap {
    /// Wraps row-major points; fails when the count does not match the size.
    pub fn new(size: ImageSize, points: Vec<Point3>) -> Result<Self, CoreError> {
        if points.len() != size.pixel_count() {
            return Err(CoreError::PointmapSize {
                width: size.width,
                height: size.height,
                found: points.len(),
            });
        }
        Ok(Self { size, points })
    }

    /// A pointmap whose every pixel is invalid.
    pub fn invalid(size: ImageSize) -> Self {
        Self {
            size,
            points: vec![[f32::NAN; 3]; size.pixel_count()],
        }
    }

    pub fn size(&self) -> ImageSize {
        self.size
    }

    pub fn width(&self) -> u32 {
        self.size.width
    }

    pub fn height(&self) -> u32 {
        self.size.height
    }

    pub fn points(&self) -> &[Point3] {
        &self.points
    }

    pub fn points_mut(&mut self) -> &mut [Point3] {
        &mut self.points
    }

    /// The point at a pixel index, if it is valid.
    #[inline]
    pub fn valid_at(&self, index: u32) -> Option<Point3> {
        let p = self.points.get(index as usize)?;
        is_valid_point(p).then_some(*p)
    }

    /// The point at a pixel, if the pixel is inside and its point valid.
    pub fn get(&self, p: Pixel) -> Option<Point3> {
        if !self.size.contains(p) {
            return None;
        }
        self.valid_at(self.size.index(p))
    }
}

/// Matches between frame `frame_a` and a later frame `frame_b`: `matches[i] = (pixel in A, pixel in B)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairMatches {
    pub frame_a: u32,
    pub frame_b: u32,
    pub matches: Vec<(Pixel, Pixel)>,
}

/// Everything the map is built from: one pointmap per frame (all of one size), optional
/// per-pixel confidences, and pairwise matches between each frame and the next |W| frames.
#[derive(Debug, Clone, Default)]
pub struct TeachRun {
    pub pointmaps: Vec<Pointmap>,
    /// Either empty or one confidence image (row-major, `width * height`) per frame.
    pub confidences: Vec<Vec<f32>>,
    pub pairs: Vec<PairMatches>,
}

impl TeachRun {
    /// Drops the matches of each pair that fail [`crate::verify::verify_matches`] between the two
    /// frames' pointmaps; returns how many were dropped. Pairs naming a frame without a pointmap are
    /// left as they are (building the map reports them).
    pub fn verify_matches(&mut self, options: &crate::verify::VerifyOptions) -> usize {
        let mut dropped = 0;
        for pair in &mut self.pairs {
            let (Some(a), Some(b)) = (
                self.pointmaps.get(pair.frame_a as usize),
                self.pointmaps.get(pair.frame_b as usize),
            ) else {
                continue;
            };
            dropped += crate::verify::retain_verified(a, b, &mut pair.matches, options);
        }
        dropped
    }
}

impl TeachRun {
    pub fn frame_count(&self) -> usize {
        self.pointmaps.len()
    }

    /// The shared image size, or `None` for a run without frames.
    pub fn image_size(&self) -> Option<ImageSize> {
        self.pointmaps.first().map(Pointmap::size)
    }

    /// Checks the invariants `PixelMap::build` relies on.
    pub fn validate(&self) -> Result<(), CoreError> {
        let Some(size) = self.image_size() else {
            return Err(CoreError::NoFrames);
        };
        for (frame, pm) in self.pointmaps.iter().enumerate() {
            if pm.size() != size {
                return Err(CoreError::MixedImageSizes { frame: frame as u32 });
            }
        }
        if !self.confidences.is_empty() {
            if self.confidences.len() != self.pointmaps.len() {
                return Err(CoreError::ConfidenceCount {
                    expected: self.pointmaps.len(),
                    found: self.confidences.len(),
                });
            }
            for (frame, c) in self.confidences.iter().enumerate() {
                if c.len() != size.pixel_count() {
                    return Err(CoreError::ConfidenceSize { frame: frame as u32 });
                }
            }
        }
        let frames = self.pointmaps.len() as u32;
        for pair in &self.pairs {
            if pair.frame_a >= frames || pair.frame_b >= frames || pair.frame_a == pair.frame_b {
                return Err(CoreError::PairFrames {
                    frame_a: pair.frame_a,
                    frame_b: pair.frame_b,
                    frames,
                });
            }
            for (row, (a, b)) in pair.matches.iter().enumerate() {
                if !size.contains(*a) || !size.contains(*b) {
                    return Err(CoreError::MatchOutOfImage {
                        frame_a: pair.frame_a,
                        frame_b: pair.frame_b,
                        row,
                    });
                }
            }
        }
        Ok(())
    }
}

/// An axis-aligned box, used for branch-and-bound pruning.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: Point3,
    pub max: Point3,
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb {
        min: [f32::INFINITY; 3],
        max: [f32::NEG_INFINITY; 3],
    };

    pub fn is_empty(&self) -> bool {
        self.min[0] > self.max[0]
    }

    #[inline]
    pub fn grow(&mut self, p: &Point3) {
        for k in 0..3 {
            self.min[k] = self.min[k].min(p[k]);
            self.max[k] = self.max[k].max(p[k]);
        }
    }

    pub fn union(&self, other: &Aabb) -> Aabb {
        let mut out = *self;
        for k in 0..3 {
            out.min[k] = out.min[k].min(other.min[k]);
            out.max[k] = out.max[k].max(other.max[k]);
        }
        out
    }

    /// Smallest squared distance from a point to the box (0 inside).
    #[inline]
    pub fn min_distance_squared(&self, p: &Point3) -> f32 {
        let mut d = 0.0;
        for k in 0..3 {
            let e = (self.min[k] - p[k]).max(0.0).max(p[k] - self.max[k]);
            d += e * e;
        }
        d
    }

    /// Largest squared distance from a point to any point of the box.
    #[inline]
    pub fn max_distance_squared(&self, p: &Point3) -> f32 {
        let mut d = 0.0;
        for k in 0..3 {
            let e = (p[k] - self.min[k]).abs().max((self.max[k] - p[k]).abs());
            d += e * e;
        }
        d
    }

    /// Smallest squared distance between any two points of two boxes.
    #[inline]
    pub fn box_min_distance_squared(&self, other: &Aabb) -> f32 {
        let mut d = 0.0;
        for k in 0..3 {
            let e = (self.min[k] - other.max[k])
                .max(0.0)
                .max(other.min[k] - self.max[k]);
            d += e * e;
        }
        d
    }
}
