//! MASt3R (paper §III-A) in candle: a pair of images in, per-pixel 3D pointmaps (both in the first
//! image's camera frame), confidences and 24-dim local descriptors out; plus fast reciprocal nearest
//! neighbour matching of the descriptors.
//!
//! - [`Mast3rConfig`] holds every size (defaults: the released
//!   `MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric`); [`Mast3rWeights`] loads the official
//!   checkpoint by its own tensor names from `.pth` or `.safetensors` (with the `layer_rn` aliases).
//! - [`Mast3rBackbone`] runs the ViT encoder with RoPE2D and the two cross-attending decoders (on
//!   the CPU through [`kernels`]: gemm on strided views, in-place vectorised element-wise work);
//!   [`MastHead`] (one per view) runs the DPT head, the local-feature MLP and the post-processing.
//! - [`fast_reciprocal_nns`] and [`sparse_ga_correspondences`] match the descriptors.
//!
//! Verified number by number against the official PyTorch code's outputs on the tiny random-weight
//! fixtures in `shared/fixtures/mast3r-tiny` (see `tests/`), and [`load_image`] prepares images as the
//! official loader does (Pillow-exact resampling, crop, normalisation). [`Mast3r`] runs
//! the whole network (`mast3r-nav match` uses it), or its parts for a loop that reuses them
//! ([`Mast3r::encode`], [`Mast3r::self_geometry`], [`Mast3r::pair_descriptors`]: pairs decoded as
//! one batch, heads computing only descriptors). [`Mast3rMatcher`] is its [`mnav_core::Matcher`].
//!
//! ```no_run
//! use candle_core::Device;
//! use mnav_matcher::{HeadConfig, Mast3rBackbone, Mast3rConfig, MastHead};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let path = "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.safetensors";
//! let backbone = Mast3rBackbone::from_checkpoint(&Mast3rConfig::default(), std::path::Path::new(path), &Device::Cpu)?;
//! let bytes = std::fs::read(path)?;
//! let head1 = MastHead::from_safetensors_bytes(&HeadConfig::released(), bytes, 1)?;
//! # let (img1, img2) = (candle_core::Tensor::zeros((1, 3, 384, 512), candle_core::DType::F32, &Device::Cpu)?, candle_core::Tensor::zeros((1, 3, 384, 512), candle_core::DType::F32, &Device::Cpu)?);
//! let (view1, _view2) = backbone.forward(&img1, &img2)?;
//! let out = head1.forward(&view1.hidden, view1.grid, (384, 512))?;
//! assert_eq!(out.pts3d.len(), 384 * 512 * 3);
//! # Ok(())
//! # }
//! ```

// Backbone: configuration, weights, patch embedding, RoPE2D, encoder and decoder.
pub mod backbone;
pub mod config;
pub mod kernels;
pub mod rope;
pub mod weights;

// Heads and matching: DPT + local-feature MLP, post-processing, reciprocal nearest neighbours.
pub mod head;
pub mod matching;
pub mod model;
pub mod nhwc;

// Image preprocessing (the official load_images resize, crop and normalisation).
pub mod preprocess;

// Re-exports of the backbone (edited by the backbone work only):
pub use backbone::{EncodedView, Mast3rBackbone, Trace, ViewTokens};
pub use config::Mast3rConfig;
pub use rope::{Rope2d, RopeTables};
pub use weights::{
    Mast3rWeights, MatcherError, OFFICIAL_CHECKPOINT_FILE, OFFICIAL_CHECKPOINT_HF_REPO, layer_rn_alias,
};

// Re-exports of the heads and matching (edited by the heads work only):
pub use head::{
    HeadConfig, HeadDescriptors, HeadError, HeadOutput, MastHead, descriptors_from_local, points_from_dpt,
};
pub use matching::{
    DescMap, DescriptorSearch, MatchError, MatchOptions, Matches, NnBackend, PreparedSearch,
    SymmetricMatches, ViewFeatures, fast_reciprocal_nns, fast_reciprocal_nns_with, sparse_ga_correspondences,
};

// Re-exports of the preprocessing (edited by the preprocessing work only):
pub use model::{
    Mast3r, Mast3rBackend, Mast3rMatcher, PairOutput, batch_pairs, config_from_json, device_by_name,
    infer_config, load_checkpoint, random_weights,
};
pub use preprocess::{PreparedImage, PreprocessError, ResampleFilter, load_image, prepare_rgb};
