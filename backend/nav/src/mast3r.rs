//! MASt3R for robots that are not the simulator: the loaded model ([`Mast3rService`]; map builds
//! match recorded frames with it) and the localiser that matches each camera frame with a submap
//! around the last localisation ([`Mast3rLocaliser`]). The encoder sees one image at a time, so
//! each frame is encoded once: a map frame the first time it is matched, a camera frame once for
//! its self-pair (its pointmap) and its pairs with the submap, decoded as one batch whose heads
//! compute only the descriptors matching reads ([`Mast3rLoop`]). Images are resized and cropped to the
//! model's input (512 on the long side for the released checkpoint); maps store the model-size
//! images, so goal clicks are in their pixels.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::Mutex;
use std::time::Instant;

use mnav_core::{
    ImageGeometry, MinPlusBackend, NodeCosts, PairCorrespondences, PixelMap, Pointmap, Query, QueryCostmap,
    ReferenceMatches, TeachRun, VerifyOptions,
};
use mnav_matcher::matching::DescriptorSearch;
use mnav_matcher::{
    EncodedView, Mast3r, Mast3rBackend, Mast3rConfig, Mast3rMatcher, Mast3rWeights, MatchOptions,
    PreparedImage, config_from_json, device_by_name, load_checkpoint, prepare_rgb,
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
    /// Where the loop's encodings, self-pairs and pair batches run when not on `matcher`'s model
    /// (a GPU through wgpu); the model takes over for good at its first failure.
    backend: Option<Arc<dyn Mast3rBackend>>,
    /// Why the backend was given up, once it failed.
    backend_failure: Mutex<Option<String>>,
}

impl Mast3rService {
    /// Loads the model; its descriptor search runs on `search` (a GPU) when given.
    pub fn load(
        settings: &Mast3rSettings,
        search: Option<Arc<dyn DescriptorSearch + Send + Sync>>,
    ) -> Result<Self, NavError> {
        Self::load_with(settings, search, |_, _| Ok(None))
    }

    /// [`Self::load`], then `accelerate` may build a backend for the loop's work from the loaded
    /// sizes and weights ([`Self::with_backend`]: a GPU through wgpu, say).
    pub fn load_with(
        settings: &Mast3rSettings,
        search: Option<Arc<dyn DescriptorSearch + Send + Sync>>,
        accelerate: impl FnOnce(&Mast3rConfig, &Mast3rWeights) -> Result<Option<Arc<dyn Mast3rBackend>>, NavError>,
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
        let (config, weights) = load_checkpoint(&settings.weights, config.as_ref(), &device)?;
        let model = Mast3r::from_weights(&config, &weights)?;
        let service = Self::new(model, settings.size, search);
        Ok(match accelerate(&config, &weights)? {
            Some(backend) => service.with_backend(backend),
            None => service,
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

    /// A service around a model already built (a benchmark's random weights, say).
    pub fn new(model: Mast3r, size: u32, search: Option<Arc<dyn DescriptorSearch + Send + Sync>>) -> Self {
        Self {
            matcher: Mast3rMatcher {
                model,
                options: MatchOptions::default(),
                search,
            },
            size,
            backend: None,
            backend_failure: Mutex::new(None),
        }
    }

    /// Runs the loop's work (encodings, self-pairs, pair batches) on `backend`, the loaded model
    /// standing by.
    pub fn with_backend(mut self, backend: Arc<dyn Mast3rBackend>) -> Self {
        tracing::info!("MASt3R runs on {}", backend.describe());
        self.backend = Some(backend);
        self
    }

    /// Where the loop's work runs now (and why the CPU, when a GPU was given up).
    pub fn describe(&self) -> String {
        let model = Mast3rBackend::describe(&self.matcher.model);
        match (self.active(), self.failure()) {
            (Some(b), _) => b.describe(),
            (None, Some(why)) => format!("{model} ({why})"),
            (None, None) => model,
        }
    }

    fn failure(&self) -> Option<String> {
        self.backend_failure.lock().ok().and_then(|f| f.clone())
    }

    fn active(&self) -> Option<&dyn Mast3rBackend> {
        self.backend.as_deref().filter(|_| self.failure().is_none())
    }

    /// `work` on the backend, or on the loaded model when there is none or it fails (from then on).
    fn on_backend<T>(
        &self,
        work: impl Fn(&dyn Mast3rBackend) -> Result<T, mnav_matcher::MatcherError>,
    ) -> Result<T, NavError> {
        if let Some(backend) = self.active() {
            match work(backend) {
                Ok(v) => return Ok(v),
                Err(e) => {
                    let why = format!("{} failed: {e}", backend.describe());
                    tracing::warn!("MASt3R on {why}; the CPU takes over");
                    if let Ok(mut f) = self.backend_failure.lock() {
                        f.get_or_insert(why);
                    }
                }
            }
        }
        Ok(work(&self.matcher.model)?)
    }

    /// The encoder's output for an image (a map frame's is computed once and reused).
    pub fn encode(&self, image: &PreparedImage) -> Result<EncodedView, NavError> {
        self.on_backend(|b| b.encode(&image.tensor))
    }

    /// An image's encoding read from `stored` (a map's, [`encoding_file`]) when that holds one for
    /// the image's size, else computed (a file that does not fit is warned about).
    pub fn stored_or_encode(
        &self,
        image: &PreparedImage,
        stored: Option<&Path>,
    ) -> Result<EncodedView, NavError> {
        if let Some(path) = stored {
            match std::fs::read(path) {
                Ok(bytes) => {
                    let model = &self.matcher.model;
                    let p = model.config().patch_size as u32;
                    let grid = ((image.height / p) as usize, (image.width / p) as usize);
                    match EncodedView::from_safetensors(&bytes, model.device()) {
                        Ok(e) if e.grid == grid => return Ok(e),
                        Ok(e) => tracing::warn!(
                            "{}: stored for a {:?} token grid, not this {}×{} image's {grid:?}; encoding it again",
                            path.display(),
                            e.grid,
                            image.width,
                            image.height
                        ),
                        Err(e) => tracing::warn!("{}: {e}; encoding the frame again", path.display()),
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => tracing::warn!("{}: {e}; encoding the frame again", path.display()),
            }
        }
        self.encode(image)
    }

    /// An encoded image's own geometry: head 1 of its self-pair.
    pub fn geometry_of(&self, encoded: &EncodedView) -> Result<ImageGeometry, NavError> {
        let out = self.on_backend(|b| b.self_geometry(encoded))?;
        Ok(Mast3rMatcher::geometry_from(out)?)
    }

    /// An encoded image's correspondences with each of `others`: the pairs decoded as one batch
    /// and matched on their descriptors alone.
    pub fn correspondences_of(
        &self,
        encoded: &EncodedView,
        others: &[&EncodedView],
    ) -> Result<Vec<PairCorrespondences>, NavError> {
        self.on_backend(|b| b.pair_descriptors(encoded, others))?
            .iter()
            .map(|pair| Ok(self.matcher.match_descriptors(pair)?))
            .collect()
    }

    /// What the loop did before encodings were reused: the whole network on the self-pair and on
    /// each pair (both encoders, both heads with their DPTs). Kept so `bench nav` measures the gain.
    pub fn localise_whole_pairs(
        &self,
        query: &PreparedImage,
        maps: &[&PreparedImage],
    ) -> Result<(ImageGeometry, Vec<PairCorrespondences>), NavError> {
        let model = &self.matcher.model;
        let geometry = Mast3rMatcher::geometry_from(model.infer(&query.tensor, &query.tensor)?.view1)?;
        let pairs = maps
            .iter()
            .map(|m| {
                let out = model.infer(&query.tensor, &m.tensor)?;
                Ok(self
                    .matcher
                    .match_descriptors(&[out.view1.into(), out.view2.into()])?)
            })
            .collect::<Result<Vec<_>, NavError>>()?;
        Ok((geometry, pairs))
    }
}

/// Folder of a map's stored encodings (one f16 safetensors file per frame,
/// [`EncodedView::to_f16_safetensors`]).
pub const ENCODINGS_DIR: &str = "encodings";

/// The file of map frame `index`'s stored encoding in the map folder `dir`.
pub fn encoding_file(dir: &Path, index: usize) -> PathBuf {
    dir.join(ENCODINGS_DIR).join(format!("{index:06}.safetensors"))
}

/// Map frames matched per camera frame (the published oracle's 2 × radius 4).
const SUBMAP: usize = 8;

/// How the localiser runs MASt3R per camera frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mast3rLoop {
    /// Map frames encoded once; per frame one encoding, the self-pair and one batch of pairs whose
    /// heads compute only descriptors ([`Mast3rService::geometry_of`],
    /// [`Mast3rService::correspondences_of`]).
    #[default]
    Encoded,
    /// The whole network per pair, as before ([`Mast3rService::localise_whole_pairs`]).
    WholePairs,
}

/// MASt3R localisation: the camera frame matched with the submap around the last localisation.
pub struct Mast3rLocaliser {
    map: PixelMap,
    costs: NodeCosts,
    run: TeachRun,
    images: Vec<PreparedImage>,
    /// The map frames' encodings ([`Mast3rLoop::Encoded`]), each made the first time its frame
    /// is in a submap.
    encodings: Vec<Option<EncodedView>>,
    service: Arc<Mast3rService>,
    mode: Mast3rLoop,
    /// The map folder whose stored encodings are read before any frame is encoded here.
    stored: Option<PathBuf>,
    /// The map frame with the most matches at the previous frame.
    last: Option<usize>,
}

impl Mast3rLocaliser {
    /// `images` are the map frames' images as recorded (any size; prepared here, encoded when
    /// first matched).
    pub fn new(
        map: PixelMap,
        costs: NodeCosts,
        run: TeachRun,
        images: &[(Vec<u8>, u32, u32)],
        service: Arc<Mast3rService>,
    ) -> Result<Self, NavError> {
        Self::with_loop(map, costs, run, images, service, Mast3rLoop::default())
    }

    /// [`Self::new`] running MASt3R the way `mode` says.
    pub fn with_loop(
        map: PixelMap,
        costs: NodeCosts,
        run: TeachRun,
        images: &[(Vec<u8>, u32, u32)],
        service: Arc<Mast3rService>,
        mode: Mast3rLoop,
    ) -> Result<Self, NavError> {
        let images = images
            .iter()
            .map(|(rgb, w, h)| service.prepare(rgb, *w, *h))
            .collect::<Result<Vec<_>, _>>()?;
        let encodings = vec![None; images.len()];
        Ok(Self {
            map,
            costs,
            run,
            images,
            encodings,
            service,
            mode,
            stored: None,
            last: None,
        })
    }

    /// Reads map frames' encodings from the map folder `dir` (written by the map build) where
    /// they are there and fit the image size; the others are encoded when first matched.
    pub fn with_stored_encodings(mut self, dir: PathBuf) -> Self {
        self.stored = Some(dir);
        self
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
        timings: &mut StageSeconds,
    ) -> Result<(QueryCostmap, Pointmap), NavError> {
        let image = self.service.prepare(camera.rgb, camera.width, camera.height)?;
        let submap = self.submap();
        let (geometry, found) = match self.mode {
            Mast3rLoop::Encoded => {
                let t = Instant::now();
                for &c in &submap {
                    if self.encodings[c].is_none() {
                        let stored = self.stored.as_deref().map(|dir| encoding_file(dir, c));
                        self.encodings[c] = Some(
                            self.service
                                .stored_or_encode(&self.images[c], stored.as_deref())?,
                        );
                    }
                }
                timings.insert("encode_map_frames".into(), t.elapsed().as_secs_f64());
                let query = self.service.encode(&image)?;
                let maps: Vec<&EncodedView> = submap
                    .iter()
                    .filter_map(|&c| self.encodings[c].as_ref())
                    .collect();
                (
                    self.service.geometry_of(&query)?,
                    self.service.correspondences_of(&query, &maps)?,
                )
            }
            Mast3rLoop::WholePairs => {
                let maps: Vec<&PreparedImage> = submap.iter().map(|&c| &self.images[c]).collect();
                self.service.localise_whole_pairs(&image, &maps)?
            }
        };
        let references: Vec<ReferenceMatches> = submap
            .iter()
            .zip(found)
            .map(|(&c, found)| ReferenceMatches {
                frame: c as u32,
                matches: found.matches,
            })
            .collect();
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
        let result = self.costmap(&camera, compute, timings);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The tiny fixture's model (random weights from the official code), when beside the repository.
    fn service() -> Option<(Mast3rService, PathBuf)> {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/mast3r-tiny");
        if !dir.join("model.safetensors").exists() {
            eprintln!("skipped: the MASt3R fixtures are not beside the repository");
            return None;
        }
        let settings = Mast3rSettings {
            weights: dir.join("model.safetensors"),
            config: Some(dir.join("config.json")),
            size: 64,
            device: "cpu".into(),
        };
        Some((Mast3rService::load(&settings, None).unwrap(), dir))
    }

    /// A GPU that fails at once.
    struct Broken;

    impl Mast3rBackend for Broken {
        fn describe(&self) -> String {
            "wgpu: a lost GPU".into()
        }
        fn encode(&self, _: &candle_core::Tensor) -> Result<EncodedView, mnav_matcher::MatcherError> {
            Err(mnav_matcher::MatcherError::Config("device lost".into()))
        }
        fn self_geometry(
            &self,
            _: &EncodedView,
        ) -> Result<mnav_matcher::HeadOutput, mnav_matcher::MatcherError> {
            unreachable!("given up after the first failure")
        }
        fn pair_descriptors(
            &self,
            _: &EncodedView,
            _: &[&EncodedView],
        ) -> Result<Vec<[mnav_matcher::HeadDescriptors; 2]>, mnav_matcher::MatcherError> {
            unreachable!("given up after the first failure")
        }
    }

    #[test]
    fn a_failing_backend_hands_the_loop_to_the_cpu_for_good_and_says_why() {
        let Some((service, dir)) = service() else { return };
        let path = dir.join("images_model_size/pair1_view1.png");
        let image = mnav_matcher::load_image(&path, 64, &candle_core::Device::Cpu).unwrap();
        let want = service.encode(&image).unwrap();
        assert_eq!(service.describe(), "cpu");
        let service = service.with_backend(Arc::new(Broken));
        assert_eq!(service.describe(), "wgpu: a lost GPU");
        let got = service.encode(&image).unwrap();
        assert_eq!(
            got.tokens.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            want.tokens.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        let described = service.describe();
        assert!(
            described.starts_with("cpu (wgpu: a lost GPU failed: ") && described.contains("device lost"),
            "{described}"
        );
        // Geometry and pairs run on the CPU from now on (the broken backend would panic).
        assert!(service.geometry_of(&got).is_ok());
        assert_eq!(service.correspondences_of(&got, &[&got]).unwrap().len(), 1);
    }

    #[test]
    fn a_stored_encoding_is_read_when_it_fits_and_computed_when_not() {
        let Some((service, dir)) = service() else { return };
        let image = |name: &str| {
            let path = dir.join("images_model_size").join(name);
            mnav_matcher::load_image(&path, 64, &candle_core::Device::Cpu).unwrap()
        };
        let (frame, other, portrait) = (
            image("pair1_view1.png"),
            image("pair3_view1.png"),
            image("pair2_view1.png"),
        );
        let folder = tempfile::tempdir().unwrap();
        let path = encoding_file(folder.path(), 3);
        let tokens = |e: &EncodedView| e.tokens.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let computed = tokens(&service.encode(&frame).unwrap());
        // No file: computed.
        assert_eq!(
            tokens(&service.stored_or_encode(&frame, Some(&path)).unwrap()),
            computed
        );
        // A file is read (here another frame's encoding of the same size, so the read shows).
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let stored = service.encode(&other).unwrap();
        std::fs::write(&path, stored.to_f16_safetensors().unwrap()).unwrap();
        let read = tokens(&service.stored_or_encode(&frame, Some(&path)).unwrap());
        assert_ne!(read, computed);
        assert!(
            read.iter()
                .zip(tokens(&stored))
                .all(|(a, b)| (a - b).abs() <= b.abs() * 1e-3 + 1e-6)
        );
        // A file for another size, or not an encoding: computed again.
        std::fs::write(
            &path,
            service.encode(&portrait).unwrap().to_f16_safetensors().unwrap(),
        )
        .unwrap();
        assert_eq!(
            tokens(&service.stored_or_encode(&frame, Some(&path)).unwrap()),
            computed
        );
        std::fs::write(&path, b"torn").unwrap();
        assert_eq!(
            tokens(&service.stored_or_encode(&frame, Some(&path)).unwrap()),
            computed
        );
    }

    #[test]
    fn the_encoded_loop_finds_what_the_whole_network_per_pair_finds() {
        let Some((service, dir)) = service() else { return };
        let image = |name: &str| {
            let path = dir.join("images_model_size").join(name);
            mnav_matcher::load_image(&path, 64, &candle_core::Device::Cpu).unwrap()
        };
        let query = image("pair1_view1.png");
        let maps = [
            image("pair1_view2.png"),
            image("pair3_view1.png"),
            image("pair1_view1.png"),
        ];
        let refs: Vec<&PreparedImage> = maps.iter().collect();
        let (whole_geometry, whole) = service.localise_whole_pairs(&query, &refs).unwrap();
        let encoded = service.encode(&query).unwrap();
        let map_encodings: Vec<EncodedView> = maps.iter().map(|m| service.encode(m).unwrap()).collect();
        let geometry = service.geometry_of(&encoded).unwrap();
        let found = service
            .correspondences_of(&encoded, &map_encodings.iter().collect::<Vec<_>>())
            .unwrap();
        let error = geometry
            .pointmap
            .points()
            .iter()
            .zip(whole_geometry.pointmap.points())
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
            .fold(0.0, f32::max);
        assert!(error <= 1e-4, "pointmaps differ by {error}");
        assert_eq!(found.len(), whole.len());
        for (k, (a, b)) in found.iter().zip(&whole).enumerate() {
            let theirs: std::collections::HashSet<_> = b.matches.iter().collect();
            let shared = a.matches.iter().filter(|m| theirs.contains(m)).count();
            assert!(!b.matches.is_empty());
            assert!(
                shared * 100 >= b.matches.len() * 99 && a.matches.len() * 100 <= b.matches.len() * 101,
                "map frame {k}: {shared} of {} shared, {} found",
                b.matches.len(),
                a.matches.len()
            );
        }
    }
}
