/// Errors of the RGB-D matcher: malformed images, and what the feature extractor refuses.
#[derive(Debug, thiserror::Error)]
pub enum RgbdError {
    #[error("{width}×{height} image: expected {expected} {what} values, found {found}")]
    BufferSize {
        width: u32,
        height: u32,
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error(
        "intrinsics fx={fx} fy={fy} cx={cx} cy={cy}: focal lengths must be positive and all values finite"
    )]
    Intrinsics { fx: f32, fy: f32, cx: f32, cy: f32 },
    #[error("{keypoints} keypoints but {descriptors} descriptors")]
    FeatureCount { keypoints: usize, descriptors: usize },
    #[error("features file: {0}")]
    FeaturesFile(String),
    #[error("ORB extraction failed: {0}")]
    Extraction(#[from] kornia_image::ImageError),
}
