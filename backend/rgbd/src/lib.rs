//! An RGB-D image matcher: correspondences between two colour + metric-depth images from sparse
//! ORB features, a rigid relative pose and a depth-tested dense warp. Pure algorithms, no I/O; it
//! implements [`mnav_core::Matcher`] so the map builder and the localiser can use it in place of
//! MASt3R on a robot whose camera measures depth.
//!
//! The pipeline of one pair ([`RgbdMatcher::match_pair`]):
//! 1. [`features::extract`]: ORB keypoints and 256-bit descriptors where depth is valid, once per
//!    image ([`PreparedImage`] keeps them; [`Features`] serialises).
//! 2. [`matching::mutual_matches`]: mutual nearest neighbours by Hamming distance, ratio test and
//!    a distance cap.
//! 3. [`pose::estimate_pose`]: both ends lifted with depth, Horn + RANSAC for the rigid pose
//!    (metric depth: scale 1); too few inliers and the pair is refused.
//! 4. [`densify`]: ICP on the depth points refines the pose, then every `stride`-th pixel of the
//!    first image is warped into the second and kept where the second's depth (an occlusion test)
//!    and colour agree; a pose that explains too few pixels, or under which the second view sees
//!    through the first's surfaces, is refused ([`Refusal`]).
//!
//! Measured figures and the choice of feature library: `docs/rgbd-matcher.md`.
//!
//! Images are [`RgbdImage`]s (RGB8, depth in metres with 0 / NaN / ±inf for "no reading", pinhole
//! [`Intrinsics`]); [`RgbdMatcher::geometry`](mnav_core::Matcher::geometry) is the pointmap straight
//! from depth.
//!
//! ```
//! use mnav_core::{ImageSize, Matcher};
//! use mnav_rgbd::{Intrinsics, RgbdImage, RgbdMatcher};
//!
//! let size = ImageSize::new(64, 48);
//! let k = Intrinsics::new(50.0, 50.0, 31.5, 23.5)?;
//! let image = RgbdImage::new(size, vec![128; 64 * 48 * 3], vec![2.0; 64 * 48], k)?;
//! let matcher = RgbdMatcher::default();
//! let prepared = matcher.prepare(image)?;              // features once per image
//! let geometry = matcher.geometry(&prepared)?;         // pointmap from depth
//! assert_eq!(geometry.pointmap.points()[0][2], 2.0);
//! // A flat grey image has no features: the pair is refused, with the reason.
//! let pair = matcher.match_pair(&prepared, &prepared);
//! assert!(pair.matches().is_empty() && pair.refusal().is_some());
//! # Ok::<(), mnav_rgbd::RgbdError>(())
//! ```

pub mod densify;
mod error;
pub mod features;
pub mod image;
pub mod matching;
pub mod pose;

use mnav_core::{ImageGeometry, Pixel};
use nalgebra::Isometry3;

pub use densify::{DenseMatches, DenseOptions};
pub use error::RgbdError;
pub use features::{FeatureOptions, Features, decode_features, encode_features};
pub use image::{Intrinsics, RgbdImage};
pub use matching::MatchOptions;
pub use pose::{PointPair, PoseEstimate, RansacOptions};

/// Confidence reported for pixels with valid depth: measured depth is as sure as MASt3R's most
/// confident pixels (the oracle's scale, 1 to 10). Pixels without depth get 1, the floor of that
/// convention, and a NaN point.
pub const VALID_DEPTH_CONFIDENCE: f32 = 10.0;
pub const INVALID_DEPTH_CONFIDENCE: f32 = 1.0;

/// Every setting of the matcher, by stage.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RgbdOptions {
    pub features: FeatureOptions,
    pub matching: MatchOptions,
    pub ransac: RansacOptions,
    pub dense: DenseOptions,
}

/// An image with its features, computed once ([`RgbdMatcher::prepare`]) and matched against any
/// number of others.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedImage {
    pub image: RgbdImage,
    pub features: Features,
}

/// Why a pair gave no correspondences.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// Too few descriptor matches to estimate a pose from.
    FeatureMatches { found: usize, needed: usize },
    /// No rigid pose is supported by enough feature matches.
    PoseInliers { needed: usize },
    /// The pose explains too few pixels.
    DenseMatches { found: usize, needed: usize },
    /// Under the pose the second view sees through too many of the first's surfaces.
    SeeThrough { share: f32 },
    /// The pose's matches lie on one plane (metres, RMS off it), which any motion within the
    /// plane explains as well.
    Planar { thickness: f32 },
}

/// The outcome of matching one pair.
#[derive(Debug, Clone, PartialEq)]
pub enum PairMatch {
    Matched {
        /// The refined pose: first camera frame → second.
        second_from_first: Isometry3<f32>,
        /// Feature matches that support the RANSAC pose (for a match from a tracked pose, the
        /// guided ones that anchored it, often 0).
        feature_inliers: usize,
        /// Dense, depth-tested pixel pairs (first → second).
        matches: Vec<(Pixel, Pixel)>,
    },
    Refused(Refusal),
}

impl PairMatch {
    /// The pixel pairs (none when refused).
    pub fn matches(&self) -> &[(Pixel, Pixel)] {
        match self {
            PairMatch::Matched { matches, .. } => matches,
            PairMatch::Refused(_) => &[],
        }
    }

    /// The pixel pairs, owned (none when refused).
    pub fn into_matches(self) -> Vec<(Pixel, Pixel)> {
        match self {
            PairMatch::Matched { matches, .. } => matches,
            PairMatch::Refused(_) => Vec::new(),
        }
    }

    pub fn refusal(&self) -> Option<Refusal> {
        match self {
            PairMatch::Refused(r) => Some(*r),
            PairMatch::Matched { .. } => None,
        }
    }

    pub fn second_from_first(&self) -> Option<Isometry3<f32>> {
        match self {
            PairMatch::Matched {
                second_from_first, ..
            } => Some(*second_from_first),
            PairMatch::Refused(_) => None,
        }
    }
}

/// The RGB-D matcher (see the crate docs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RgbdMatcher {
    pub options: RgbdOptions,
}

impl RgbdMatcher {
    pub fn new(options: RgbdOptions) -> Self {
        Self { options }
    }

    /// Extracts the image's features.
    pub fn prepare(&self, image: RgbdImage) -> Result<PreparedImage, RgbdError> {
        let features = features::extract(&image, &self.options.features)?;
        Ok(PreparedImage { image, features })
    }

    /// Matches `first` to `second` (see the crate docs for the stages).
    pub fn match_pair(&self, first: &PreparedImage, second: &PreparedImage) -> PairMatch {
        self.match_from_features(first, second, self.feature_pose(first, second))
    }

    /// The last stages of [`Self::match_pair`] (the dense warp and its refusals) from what
    /// [`Self::feature_pose`] found for the same two images, for a caller that already has it.
    pub fn match_from_features(
        &self,
        first: &PreparedImage,
        second: &PreparedImage,
        found: Result<(PoseEstimate, Vec<PointPair>), Refusal>,
    ) -> PairMatch {
        let (estimate, pairs) = match found {
            Ok(found) => found,
            Err(refusal) => return PairMatch::Refused(refusal),
        };
        let anchors: Vec<PointPair> = estimate.inliers.iter().map(|&k| pairs[k]).collect();
        self.dense_match(
            first,
            second,
            &estimate.second_from_first,
            &anchors,
            None,
            estimate.inliers.len(),
        )
    }

    /// The first stages of [`Self::match_pair`]: the descriptor matches lifted with both depths and
    /// the RANSAC pose they support (its inliers index the pairs). A few milliseconds, cheap
    /// enough to try against every frame of a map (a lost robot's search).
    pub fn feature_pose(
        &self,
        first: &PreparedImage,
        second: &PreparedImage,
    ) -> Result<(PoseEstimate, Vec<PointPair>), Refusal> {
        let o = &self.options;
        let needed = o.ransac.min_inliers.max(3);
        let feature_matches = matching::mutual_matches(
            first.features.descriptors(),
            second.features.descriptors(),
            &o.matching,
        );
        let pairs = lifted(first, second, &feature_matches);
        if pairs.len() < needed {
            return Err(Refusal::FeatureMatches {
                found: pairs.len(),
                needed,
            });
        }
        let estimate = pose::estimate_pose(&pairs, &o.ransac).ok_or(Refusal::PoseInliers { needed })?;
        Ok((estimate, pairs))
    }

    /// Matches `first` to `second` from a guess of their relative pose (first camera frame →
    /// second) instead of features alone: features matched near where the guess puts them (when
    /// enough agree on a pose) and the depth refine the guess by ICP, the guess holding what
    /// neither fixes; then the dense warp and the refusals of [`Self::match_pair`]. For views whose appearance differs
    /// too much to match by features — the same floor and walls seen from the other way — while
    /// the guess comes from tracking (within ICP's reach: centimetres and a few degrees).
    pub fn match_from_pose(
        &self,
        first: &PreparedImage,
        second: &PreparedImage,
        second_from_first: &Isometry3<f32>,
    ) -> PairMatch {
        let o = &self.options;
        // Features matched near where the guess puts them anchor ICP as in `match_pair`: depth
        // alone leaves a floor free to slide along itself.
        let predicted: Vec<Option<[f32; 2]>> = (0..first.features.len())
            .map(|i| {
                let p = keypoint_point(first, i)?;
                second.image.intrinsics().project(&(second_from_first * p))
            })
            .collect();
        let positions: Vec<[f32; 2]> = second.features.keypoints().iter().map(|k| [k.x, k.y]).collect();
        let radius = GUIDED_RADIUS * second.image.size().width as f32;
        let feature_matches = matching::guided_matches(
            first.features.descriptors(),
            &predicted,
            second.features.descriptors(),
            &positions,
            radius,
            &o.matching,
        );
        let pairs = lifted(first, second, &feature_matches);
        // Their RANSAC pose anchors ICP only when it agrees with the guess (a few of the guess's
        // standard deviations): a handful of look-alike planks otherwise drag the pose along
        // the floor, and the guess stays the start either way.
        let (rotation_sigma, translation_sigma) = densify::PRIOR_SIGMA;
        let anchors: Vec<PointPair> = pose::estimate_pose(&pairs, &o.ransac)
            .filter(|e| {
                let off = e.second_from_first * second_from_first.inverse();
                f64::from(off.rotation.angle()) <= 3.0 * rotation_sigma
                    && f64::from(off.translation.vector.norm()) <= 3.0 * translation_sigma
            })
            .map(|e| e.inliers.iter().map(|&k| pairs[k]).collect())
            .unwrap_or_default();
        self.dense_match(
            first,
            second,
            second_from_first,
            &anchors,
            Some(second_from_first),
            anchors.len(),
        )
    }

    /// Refines `initial` by ICP (with `anchors`), warps densely and applies the refusals.
    fn dense_match(
        &self,
        first: &PreparedImage,
        second: &PreparedImage,
        initial: &Isometry3<f32>,
        anchors: &[PointPair],
        prior: Option<&Isometry3<f32>>,
        feature_inliers: usize,
    ) -> PairMatch {
        let o = &self.options;
        let pose = densify::refine_pose(&first.image, &second.image, initial, anchors, prior, &o.dense);
        let dense = densify::dense_matches(&first.image, &second.image, &pose, &o.dense);
        if dense.matches.len() < o.dense.min_matches {
            return PairMatch::Refused(Refusal::DenseMatches {
                found: dense.matches.len(),
                needed: o.dense.min_matches,
            });
        }
        // Kept for a tracked pose too: a floor agrees with any pose at the camera's height and
        // tilt, so a wrong map frame's floor would match as well as the right one's.
        if dense.thickness < o.dense.min_thickness {
            return PairMatch::Refused(Refusal::Planar {
                thickness: dense.thickness,
            });
        }
        if dense.see_through_share() > o.dense.max_see_through {
            return PairMatch::Refused(Refusal::SeeThrough {
                share: dense.see_through_share(),
            });
        }
        let matches = dense.matches;
        PairMatch::Matched {
            second_from_first: pose,
            feature_inliers,
            matches,
        }
    }
}

/// How far (a share of the image width) a feature may lie from where a guessed pose puts it to be
/// matched by [`RgbdMatcher::match_from_pose`]: a tracked pose's error of a few degrees.
pub const GUIDED_RADIUS: f32 = 0.05;

/// A keypoint's 3-D point in its camera frame (keypoints were kept only where depth is valid).
fn keypoint_point(image: &PreparedImage, index: usize) -> Option<nalgebra::Point3<f32>> {
    let k = image.features.keypoints().get(index)?;
    image
        .image
        .pixel_near([k.x, k.y])
        .and_then(|p| image.image.point_at(p))
}

/// Both ends of each feature match lifted with depth.
fn lifted(
    first: &PreparedImage,
    second: &PreparedImage,
    matches: &[matching::FeatureMatch],
) -> Vec<PointPair> {
    matches
        .iter()
        .filter_map(|m| {
            Some(PointPair {
                first: keypoint_point(first, m.first)?,
                second: keypoint_point(second, m.second)?,
            })
        })
        .collect()
}

impl mnav_core::Matcher for RgbdMatcher {
    type Image = PreparedImage;
    type Error = RgbdError;

    fn geometry(&self, image: &PreparedImage) -> Result<ImageGeometry, RgbdError> {
        let confidence = image
            .image
            .depth()
            .iter()
            .map(|&z| {
                if image::is_valid_depth(z) {
                    VALID_DEPTH_CONFIDENCE
                } else {
                    INVALID_DEPTH_CONFIDENCE
                }
            })
            .collect();
        Ok(ImageGeometry {
            pointmap: image.image.pointmap(),
            confidence,
        })
    }

    fn correspondences(
        &self,
        first: &PreparedImage,
        second: &PreparedImage,
    ) -> Result<mnav_core::PairCorrespondences, RgbdError> {
        Ok(mnav_core::PairCorrespondences {
            matches: self.match_pair(first, second).matches().to_vec(),
        })
    }
}
