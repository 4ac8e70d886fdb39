//! MASt3R for robots that are not the simulator (`--mast3r-weights`): map builds match recorded
//! frames with it, and the navigation loop localises with it (the map frames of a submap with the
//! most matches). Images are resized and cropped to the model's input (`--mast3r-size`, 512 for the
//! released checkpoint); maps store the model-size images, so goal clicks are in their pixels.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mnav_core::{ImageGeometry, Matcher, PairCorrespondences};
use mnav_matcher::{
    Mast3r, Mast3rMatcher, MatchOptions, PreparedImage, config_from_json, device_by_name, prepare_rgb,
};

/// Where the weights are and how images are prepared.
#[derive(Debug, Clone)]
pub struct Mast3rSettings {
    pub weights: PathBuf,
    /// Network sizes as JSON (default: read off the checkpoint).
    pub config: Option<PathBuf>,
    /// Long side of the model input.
    pub size: u32,
    /// `cpu`, `cuda` or `cuda:N` ([`mnav_matcher::device_by_name`]).
    pub device: String,
}

/// The loaded model.
#[derive(Debug)]
pub struct Mast3rService {
    matcher: Mast3rMatcher,
    size: u32,
}

impl Mast3rService {
    /// Loads the model; its descriptor search runs on `compute`'s GPU when there is one.
    pub fn load(
        settings: &Mast3rSettings,
        compute: &std::sync::Arc<super::compute::Compute>,
    ) -> Result<Self> {
        let config = match &settings.config {
            Some(path) => {
                let text =
                    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                Some(config_from_json(&text).with_context(|| path.display().to_string())?)
            }
            None => None,
        };
        let device = device_by_name(&settings.device)?;
        let model = Mast3r::load(&settings.weights, config.as_ref(), &device)
            .with_context(|| format!("loading MASt3R from {}", settings.weights.display()))?;
        Ok(Self {
            matcher: Mast3rMatcher {
                model,
                options: MatchOptions::default(),
                search: compute.descriptor_search(),
            },
            size: settings.size,
        })
    }

    /// An RGB image resized and cropped to the model's input.
    pub fn prepare(&self, rgb: &[u8], width: u32, height: u32) -> Result<PreparedImage> {
        prepare_rgb(rgb, width, height, self.size, self.matcher.model.device())
            .context("preparing an image for MASt3R")
    }

    pub fn geometry(&self, image: &PreparedImage) -> Result<ImageGeometry> {
        Ok(self.matcher.geometry(image)?)
    }

    pub fn correspondences(&self, a: &PreparedImage, b: &PreparedImage) -> Result<PairCorrespondences> {
        Ok(self.matcher.correspondences(a, b)?)
    }
}
