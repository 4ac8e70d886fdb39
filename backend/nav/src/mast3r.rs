//! MASt3R for robots that are not the simulator: the loaded model ([`Mast3rService`]; map builds
//! match recorded frames with it) and the localiser that matches each camera frame with a submap
//! around the last localisation ([`Mast3rLocaliser`]). Images are resized and cropped to the
//! model's input (512 on the long side for the released checkpoint); maps store the model-size
//! images, so goal clicks are in their pixels.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use mnav_core::{
    ImageGeometry, Matcher, MinPlusBackend, NodeCosts, PairCorrespondences, PixelMap, Pointmap, Query,
    QueryCostmap, ReferenceMatches, TeachRun, VerifyOptions,
};
use mnav_matcher::matching::DescriptorSearch;
use mnav_matcher::{
    Mast3r, Mast3rMatcher, MatchOptions, PreparedImage, config_from_json, device_by_name, prepare_rgb,
};
use mnav_protocol::StageSeconds;

use crate::NavError;
use crate::localiser::{CameraImage, Localised, Localiser, Sight};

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
    /// Loads the model; its descriptor search runs on `search` (a GPU) when given.
    pub fn load(
        settings: &Mast3rSettings,
        search: Option<Arc<dyn DescriptorSearch + Send + Sync>>,
    ) -> Result<Self, NavError> {
        let config = match &settings.config {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| NavError::Read {
                    path: path.clone(),
                    source,
                })?;
                Some(config_from_json(&text)?)
            }
            None => None,
        };
        let device = device_by_name(&settings.device)?;
        let model = Mast3r::load(&settings.weights, config.as_ref(), &device)?;
        Ok(Self {
            matcher: Mast3rMatcher {
                model,
                options: MatchOptions::default(),
                search,
            },
            size: settings.size,
        })
    }

    /// An RGB image resized and cropped to the model's input.
    pub fn prepare(&self, rgb: &[u8], width: u32, height: u32) -> Result<PreparedImage, NavError> {
        Ok(prepare_rgb(
            rgb,
            width,
            height,
            self.size,
            self.matcher.model.device(),
        )?)
    }

    pub fn geometry(&self, image: &PreparedImage) -> Result<ImageGeometry, NavError> {
        Ok(self.matcher.geometry(image)?)
    }

    pub fn correspondences(
        &self,
        a: &PreparedImage,
        b: &PreparedImage,
    ) -> Result<PairCorrespondences, NavError> {
        Ok(self.matcher.correspondences(a, b)?)
    }
}

/// Map frames matched per camera frame (the published oracle's 2 × radius 4).
const SUBMAP: usize = 8;

/// MASt3R localisation: the camera frame matched with the submap around the last localisation.
pub struct Mast3rLocaliser {
    map: PixelMap,
    costs: NodeCosts,
    run: TeachRun,
    images: Vec<PreparedImage>,
    service: Arc<Mast3rService>,
    /// The map frame with the most matches at the previous frame.
    last: Option<usize>,
}

impl Mast3rLocaliser {
    /// `images` are the map frames' images as recorded (any size; prepared here).
    pub fn new(
        map: PixelMap,
        costs: NodeCosts,
        run: TeachRun,
        images: &[(Vec<u8>, u32, u32)],
        service: Arc<Mast3rService>,
    ) -> Result<Self, NavError> {
        let images = images
            .iter()
            .map(|(rgb, w, h)| service.prepare(rgb, *w, *h))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            map,
            costs,
            run,
            images,
            service,
            last: None,
        })
    }

    /// The submap: every map frame while lost (at most [`SUBMAP`], evenly spread), else the frames
    /// around the last localisation.
    fn submap(&self) -> Vec<usize> {
        let n = self.images.len();
        match self.last {
            None if n <= SUBMAP => (0..n).collect(),
            None => (0..SUBMAP).map(|k| k * (n - 1) / (SUBMAP - 1)).collect(),
            Some(last) => {
                let lo = last.saturating_sub(SUBMAP / 2);
                let hi = (lo + SUBMAP).min(n);
                (hi.saturating_sub(SUBMAP)..hi).collect()
            }
        }
    }
}

impl Mast3rLocaliser {
    /// The costmap of a camera image through the submap, and the image's pointmap.
    fn costmap(
        &mut self,
        camera: &CameraImage,
        compute: &dyn MinPlusBackend,
    ) -> Result<(QueryCostmap, Pointmap), NavError> {
        let image = self.service.prepare(camera.rgb, camera.width, camera.height)?;
        let geometry = self.service.geometry(&image)?;
        let mut references = Vec::new();
        for c in self.submap() {
            let found = self.service.correspondences(&image, &self.images[c])?;
            references.push(ReferenceMatches {
                frame: c as u32,
                matches: found.matches,
            });
        }
        self.last = references
            .iter()
            .max_by_key(|r| r.matches.len())
            .filter(|r| !r.matches.is_empty())
            .map(|r| r.frame as usize)
            .or(self.last);
        let query = Query {
            pointmap: geometry.pointmap,
            references,
        };
        Ok(query.costmap(
            &self.map,
            &self.run.pointmaps,
            &self.costs,
            Some(&VerifyOptions::default()),
            compute,
        )?)
    }
}

impl Localiser for Mast3rLocaliser {
    fn localise(
        &mut self,
        sight: &Sight,
        compute: &dyn MinPlusBackend,
        timings: &mut StageSeconds,
    ) -> Result<Localised, NavError> {
        let camera = sight
            .image
            .ok_or(NavError::Sight("MASt3R localises camera images"))?;
        let t = Instant::now();
        let result = self.costmap(&camera, compute);
        timings.insert("localise_and_costmap".into(), t.elapsed().as_secs_f64());
        let (result, pointmap) = result?;
        Ok(Localised {
            costmap: result.costmap,
            pointmap,
            reference: result.reference_frame,
            hfov: camera.hfov.unwrap_or(90f64.to_radians()) as f32,
        })
    }

    fn reachable_nodes(&self) -> usize {
        self.costs.reachable_count()
    }
}

impl std::fmt::Debug for Mast3rLocaliser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mast3rLocaliser")
            .field("last", &self.last)
            .finish_non_exhaustive()
    }
}
