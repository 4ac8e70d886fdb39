//! Maps: the build job (recording → matches → pixel graph → files), loading a map for navigation,
//! and goal regions from a click.
//!
//! A simulated robot's recording is matched by the simulator's oracle (its frames re-rendered at the
//! recorded ground-truth poses, as the paper's evaluation does). A real robot's recording is matched
//! by MASt3R ([`crate::mast3r`]; the server needs `--mast3r-weights`): each frame's pointmap from
//! its self-pair, correspondences with the next [`WINDOW`] frames.
//!
//! A map folder is a teach bundle (`FORMATS.md`: `meta.json`, `frames/`, `pointmaps/`, `conf/`,
//! `matches/`) plus `map.mnav` (the graph) and, for the simulator, `poses.json`. It holds
//! everything navigation needs, so deleting the recording does not break the map.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use mnav_core::{BuildOptions, Goal, IntraStrategy, Pixel, PixelMap, TeachRun};
use mnav_protocol::StageSeconds;
use mnav_protocol::api::{ImageSize, Job, MapInfo, MapMatcher};
use mnav_sim::SceneSource;
use mnav_sim::render::{CameraSpec, Frame, Pose2};
use mnav_sim::scene::Scene;
use mnav_sim::teach::{TeachConfig, TeachRecording, is_object, record_teach_with_progress, render_keyframes};

use crate::store::{MapRow, RecordingRow, SimRecordingInfo, Store, now};
use mnav_nav::mast3r::Mast3rService;

/// The graph file inside a map folder.
pub const MAP_FILE: &str = "map.mnav";
/// Ground-truth poses of a simulated map's frames.
pub const POSES_FILE: &str = "poses.json";
/// The RGB-D matcher's features of a map's frames ([`mnav_rgbd::encode_features`]).
pub const FEATURES_FILE: &str = "features.bin";
/// Radius (pixels) of the region around a click that hits no object.
pub const DISC_RADIUS: i64 = 12;
/// Each frame is matched with this many following frames (|W|).
pub const WINDOW: usize = 3;

/// The teach configuration of a simulated recording (camera as recorded, oracle defaults).
pub fn sim_teach_config(sim: &SimRecordingInfo, size: ImageSize) -> TeachConfig {
    TeachConfig {
        camera: CameraSpec {
            width: size.width,
            height: size.height,
            hfov_degrees: sim.hfov_degrees,
            mount_height: sim.camera_height,
        },
        ..TeachConfig::default()
    }
}

/// Scenes by source text, built once.
#[derive(Debug, Default)]
pub struct SceneCache(Mutex<HashMap<String, Arc<Scene>>>);

impl SceneCache {
    pub fn insert(&self, source: &str, scene: Arc<Scene>) {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(source.to_string(), scene);
    }

    pub fn get(&self, source: &str) -> Result<Arc<Scene>> {
        if let Some(s) = self.0.lock().unwrap_or_else(|p| p.into_inner()).get(source) {
            return Ok(s.clone());
        }
        let scene = Arc::new(
            source
                .parse::<SceneSource>()
                .with_context(|| format!("scene {source:?}"))?
                .build()
                .with_context(|| format!("building scene {source:?}"))?,
        );
        self.insert(source, scene.clone());
        Ok(scene)
    }
}

/// Options of a build, checked.
#[derive(Debug, Clone)]
pub struct BuildRequest {
    pub recording: RecordingRow,
    pub name: String,
    pub options: BuildOptions,
    pub matcher: MapMatcher,
}

/// Reports a job's progress; returns `false` once the job was cancelled.
struct Progress<'a> {
    job: Job,
    store: &'a Store,
    cancel: &'a AtomicBool,
    publish: &'a (dyn Fn(&Job) + Sync),
    last: Instant,
}

impl Progress<'_> {
    fn report(&mut self, progress: f64, message: &str) -> bool {
        let now = Instant::now();
        // Throttled: a row write and a broadcast at most every 100 ms, and at every stage change.
        if message != self.job.message || now.duration_since(self.last).as_millis() >= 100 {
            self.job.progress = progress.clamp(0.0, 1.0);
            self.job.message = message.to_string();
            self.job.state = "running".into();
            if let Err(e) = self.store.update_job(&self.job) {
                tracing::warn!("job {}: {e}", self.job.id);
            }
            (self.publish)(&self.job);
            self.last = now;
        }
        !self.cancel.load(Ordering::Relaxed)
    }
}

/// Running jobs' cancel flags.
#[derive(Debug, Default)]
pub struct Jobs(Mutex<HashMap<i64, Arc<AtomicBool>>>);

impl Jobs {
    fn flags(&self) -> std::sync::MutexGuard<'_, HashMap<i64, Arc<AtomicBool>>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn register(&self, id: i64) -> Arc<AtomicBool> {
        let flag = Arc::new(AtomicBool::new(false));
        self.flags().insert(id, flag.clone());
        flag
    }

    /// Asks a running job to stop; `false` if it is not running.
    pub fn cancel(&self, id: i64) -> bool {
        match self.flags().get(&id) {
            Some(flag) => {
                flag.store(true, Ordering::Relaxed);
                true
            }
            None => false,
        }
    }

    pub fn finish(&self, id: i64) {
        self.flags().remove(&id);
    }
}

/// Runs a build job to its end (blocking: call from a blocking thread). The job's final state is
/// written to the store and published.
pub fn run_build(
    store: &Store,
    scenes: &SceneCache,
    mast3r: Option<&Mast3rService>,
    request: BuildRequest,
    job: Job,
    cancel: &AtomicBool,
    publish: &(dyn Fn(&Job) + Sync),
) -> Job {
    let mut progress = Progress {
        job,
        store,
        cancel,
        publish,
        last: Instant::now(),
    };
    let outcome = build(store, scenes, mast3r, &request, &mut progress);
    let mut job = progress.job;
    job.finished_at = Some(now());
    match outcome {
        Ok(Some(map)) => {
            job.state = "done".into();
            job.progress = 1.0;
            job.message = format!("map {map} built");
            job.map = Some(map);
        }
        Ok(None) => {
            job.state = "cancelled".into();
            job.message = "cancelled".into();
        }
        Err(e) => {
            job.state = "failed".into();
            job.message = format!("{e:#}");
        }
    }
    if let Err(e) = store.update_job(&job) {
        tracing::warn!("job {}: {e}", job.id);
    }
    publish(&job);
    job
}

fn build(
    store: &Store,
    scenes: &SceneCache,
    mast3r: Option<&Mast3rService>,
    request: &BuildRequest,
    progress: &mut Progress,
) -> Result<Option<i64>> {
    let recording = &request.recording;
    let id = recording.public.id;
    let frames = store.frames(id)?;
    if frames.len() < 2 {
        bail!(
            "recording {id} has {} frame(s); a map needs at least 2",
            frames.len()
        );
    }
    let size = recording
        .public
        .camera
        .ok_or_else(|| anyhow!("recording {id} has no camera size"))?;
    match request.matcher {
        MapMatcher::Rgbd => return build_with_rgbd(store, request, &frames, size, progress),
        MapMatcher::Mast3r => {
            let service = mast3r.ok_or_else(|| {
                anyhow!(
                    "matching recording {id} with MASt3R needs its weights: start the server with \
                     --mast3r-weights (the released MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth), \
                     or build with the rgbd matcher if the camera sent depth"
                )
            })?;
            return build_with_mast3r(store, service, request, &frames, progress);
        }
        MapMatcher::Oracle => {}
    }
    let Some(sim) = &recording.sim else {
        bail!(
            "recording {id} comes from a real robot: the oracle knows only the simulator's scenes; \
             build with the rgbd matcher (a camera with depth) or mast3r"
        );
    };
    let poses: Vec<Pose2> = frames
        .iter()
        .map(|f| {
            f.world
                .map(|[x, z, yaw]| Pose2 { x, z, yaw })
                .ok_or_else(|| anyhow!("recording {id} frame {} has no simulator pose", f.index))
        })
        .collect::<Result<_>>()?;
    let scene = scenes.get(&sim.scene)?;
    let config = sim_teach_config(sim, size);
    let mut seconds = StageSeconds::new();
    let t = Instant::now();
    if !progress.report(0.0, "matching frames (simulator oracle)") {
        return Ok(None);
    }
    let Some(mut teach) = record_teach_with_progress(&scene, &poses, &config, &mut |done, total| {
        progress.report(
            0.8 * done as f64 / total.max(1) as f64,
            "matching frames (simulator oracle)",
        )
    }) else {
        return Ok(None);
    };
    seconds.insert("match".into(), t.elapsed().as_secs_f64());
    let poses_json = serde_json::to_vec(&SimMapPoses {
        sim: sim.clone(),
        poses: poses.iter().map(|p| [p.x, p.z, p.yaw]).collect(),
    })?;
    let images: Vec<(Vec<u8>, u32, u32)> = frames
        .iter()
        .map(|f| read_png(&store.frame_image_path(id, f.index)))
        .collect::<Result<_>>()?;
    finish(
        store,
        request,
        progress,
        MapParts {
            run: &mut teach.run,
            images: &images,
            size,
            poses_json: Some(&poses_json),
            matcher: MapMatcher::Oracle,
            features: None,
            encodings: None,
        },
        seconds,
    )
}

/// The colour images of a map's frames, `frames/NNNNNN.png`.
fn read_map_images(dir: &std::path::Path, frames: usize) -> Result<Vec<(Vec<u8>, u32, u32)>> {
    (0..frames as u32)
        .map(|i| {
            read_png(
                &dir.join(mnav_bundle::FRAMES_FOLDER)
                    .join(mnav_bundle::frame_image_name(i)),
            )
        })
        .collect()
}

/// The RGB-D matcher's map frames of the map in `dir`: its frames' `images`, their depth and the
/// features stored at build time.
fn load_rgbd_frames(
    dir: &std::path::Path,
    intrinsics: Option<&mnav_bundle::Intrinsics>,
    images: &[(Vec<u8>, u32, u32)],
    pairs: &[mnav_core::PairMatches],
) -> Result<mnav_nav::rgbd::RgbdMap> {
    let frames = images.len();
    let k = intrinsics.ok_or_else(|| anyhow!("{}: an rgbd map without intrinsics", dir.display()))?;
    let intrinsics = mnav_rgbd::Intrinsics::new(k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32)?;
    let path = dir.join(FEATURES_FILE);
    let bytes = std::fs::read(&path).with_context(|| path.display().to_string())?;
    let features = mnav_rgbd::decode_features(&bytes).with_context(|| path.display().to_string())?;
    if features.len() != frames {
        bail!(
            "{}: features of {} frames for {frames}",
            path.display(),
            features.len()
        );
    }
    let mut prepared = Vec::with_capacity(frames);
    for (i, (features, (rgb, _, _))) in features.into_iter().zip(images).enumerate() {
        let depth = mnav_bundle::read_depth_png(dir, i as u32)?
            .ok_or_else(|| anyhow!("{}: frame {i} of an rgbd map has no depth", dir.display()))?;
        let image =
            mnav_rgbd::RgbdImage::new(depth.size(), rgb.clone(), depth.metres().to_vec(), intrinsics)?;
        prepared.push(mnav_rgbd::PreparedImage { image, features });
    }
    Ok(mnav_nav::rgbd::RgbdMap::new(
        mnav_rgbd::RgbdMatcher::default(),
        prepared,
        pairs,
    ))
}

/// Reads a PNG as RGB: `(pixels, width, height)`.
fn read_png(path: &std::path::Path) -> Result<(Vec<u8>, u32, u32)> {
    let image = image::open(path)
        .with_context(|| format!("reading {}", path.display()))?
        .to_rgb8();
    let (w, h) = image.dimensions();
    Ok((image.into_raw(), w, h))
}

/// The RGB-D matcher on a recording whose camera sent depth: every frame's colour and depth
/// with the recorded intrinsics, its pointmap from the depth, matches with the next [`WINDOW`]
/// frames. A simulated recording keeps its frames' true poses (for the floor plan and the 3-D
/// view); nothing of the simulator's geometry enters the map.
fn build_with_rgbd(
    store: &Store,
    request: &BuildRequest,
    frames: &[mnav_protocol::api::RecordedFrame],
    size: ImageSize,
    progress: &mut Progress,
) -> Result<Option<i64>> {
    let recording = &request.recording;
    let id = recording.public.id;
    let k = recording.intrinsics.ok_or_else(|| {
        anyhow!("recording {id} has no camera intrinsics (camera_info): the rgbd matcher needs them")
    })?;
    let intrinsics = mnav_rgbd::Intrinsics::new(k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32)?;
    let matcher = mnav_rgbd::RgbdMatcher::default();
    let dir = store.recording_dir(id);
    let n = frames.len();
    let total = (2 * n + (0..n).map(|a| WINDOW.min(n - a - 1)).sum::<usize>()) as f64;
    let mut seconds = StageSeconds::new();
    let t = Instant::now();
    let mut prepared = Vec::with_capacity(n);
    let mut images = Vec::with_capacity(n);
    for (done, f) in frames.iter().enumerate() {
        let (rgb, w, h) = read_png(&store.frame_image_path(id, f.index))?;
        let depth = mnav_bundle::read_depth_png(&dir, f.index)?.ok_or_else(|| {
            anyhow!(
                "recording {id} frame {} has no depth (the camera sent none): build with mast3r",
                f.index
            )
        })?;
        if (w, h) != (size.width, size.height) || depth.size() != mnav_core::ImageSize::new(w, h) {
            bail!(
                "recording {id} frame {}: a {w}x{h} image with a {}x{} depth image",
                f.index,
                depth.size().width,
                depth.size().height
            );
        }
        let image =
            mnav_rgbd::RgbdImage::new(depth.size(), rgb.clone(), depth.metres().to_vec(), intrinsics)?;
        prepared.push(matcher.prepare(image)?);
        images.push((rgb, w, h));
        if !progress.report(0.8 * (done + 1) as f64 / total, "RGB-D features") {
            return Ok(None);
        }
    }
    // Odometry as level camera poses (the camera taken at the base, looking ahead): the pose a
    // pair the features refuse is matched from.
    let odometry: Vec<Pose2> = frames
        .iter()
        .map(|f| mnav_robot::sim_node::sim_pose(&crate::store::odometry_pose(f)))
        .collect();
    let matched = mnav_nav::rgbd::match_frames(
        &matcher,
        &prepared,
        WINDOW,
        &[],
        0,
        Some(&odometry),
        &mut |done, all| progress.report(0.8 * (n + done) as f64 / (n + all) as f64, "RGB-D matches"),
    )?;
    let Some(mut run) = matched else {
        return Ok(None);
    };
    seconds.insert("match".into(), t.elapsed().as_secs_f64());
    let poses_json = match &recording.sim {
        Some(sim) => {
            let poses = frames
                .iter()
                .map(|f| {
                    f.world
                        .ok_or_else(|| anyhow!("recording {id} frame {} has no simulator pose", f.index))
                })
                .collect::<Result<Vec<_>>>()?;
            Some(serde_json::to_vec(&SimMapPoses {
                sim: sim.clone(),
                poses,
            })?)
        }
        None => None,
    };
    finish(
        store,
        request,
        progress,
        MapParts {
            run: &mut run,
            images: &images,
            size,
            poses_json: poses_json.as_deref(),
            matcher: MapMatcher::Rgbd,
            features: Some(&prepared),
            encodings: None,
        },
        seconds,
    )
}

/// MASt3R on a real robot's recording: every frame prepared at the model size, its pointmap from
/// the self-pair, correspondences with the next [`WINDOW`] frames.
fn build_with_mast3r(
    store: &Store,
    service: &Mast3rService,
    request: &BuildRequest,
    frames: &[mnav_protocol::api::RecordedFrame],
    progress: &mut Progress,
) -> Result<Option<i64>> {
    let id = request.recording.public.id;
    let n = frames.len();
    let pairs: usize = (0..n).map(|a| WINDOW.min(n - a - 1)).sum();
    let total = (2 * n + pairs) as f64;
    let mut done = 0usize;
    let mut seconds = StageSeconds::new();
    let t = Instant::now();
    let mut images = Vec::with_capacity(n);
    for f in frames {
        let (rgb, w, h) = read_png(&store.frame_image_path(id, f.index))?;
        images.push(service.prepare(&rgb, w, h)?);
        done += 1;
        if !progress.report(0.8 * done as f64 / total, "preparing frames for MASt3R") {
            return Ok(None);
        }
    }
    // Each frame is encoded once; its pointmap and its pairs with the next frames come from that.
    let mut pointmaps = Vec::with_capacity(n);
    let mut confidences = Vec::with_capacity(n);
    let mut encodings = Vec::with_capacity(n);
    for image in &images {
        let encoded = service.encode(image)?;
        let geometry = service.geometry_of(&encoded)?;
        encodings.push(encoded);
        pointmaps.push(geometry.pointmap);
        confidences.push(geometry.confidence);
        done += 1;
        if !progress.report(0.8 * done as f64 / total, "MASt3R pointmaps") {
            return Ok(None);
        }
    }
    let mut pair_matches = Vec::with_capacity(pairs);
    for a in 0..n {
        let window: Vec<_> = encodings[a + 1..(a + 1 + WINDOW).min(n)].iter().collect();
        for (b, found) in (a + 1..).zip(service.correspondences_of(&encodings[a], &window)?) {
            pair_matches.push(mnav_core::PairMatches {
                frame_a: a as u32,
                frame_b: b as u32,
                matches: found.matches,
            });
        }
        done += window.len();
        if !progress.report(0.8 * done as f64 / total, "MASt3R matches") {
            return Ok(None);
        }
    }
    seconds.insert("match".into(), t.elapsed().as_secs_f64());
    let mut run = mnav_core::TeachRun {
        pointmaps,
        confidences,
        pairs: pair_matches,
    };
    let size = images
        .first()
        .map(|i| ImageSize {
            width: i.width,
            height: i.height,
        })
        .ok_or_else(|| anyhow!("recording {id} has no frames"))?;
    let rgb: Vec<(Vec<u8>, u32, u32)> = images.into_iter().map(|i| (i.rgb, i.width, i.height)).collect();
    finish(
        store,
        request,
        progress,
        MapParts {
            run: &mut run,
            images: &rgb,
            size,
            poses_json: None,
            matcher: MapMatcher::Mast3r,
            features: None,
            encodings: Some(&encodings),
        },
        seconds,
    )
}

/// What a map folder is written from.
struct MapParts<'a> {
    run: &'a mut mnav_core::TeachRun,
    /// The frames as the map's pixels are numbered (model size for MASt3R).
    images: &'a [(Vec<u8>, u32, u32)],
    size: ImageSize,
    poses_json: Option<&'a [u8]>,
    matcher: MapMatcher,
    /// The RGB-D matcher's map frames (their depth and features are stored with the map).
    features: Option<&'a [mnav_rgbd::PreparedImage]>,
    /// MASt3R's encodings of the frames (stored with the map, f16, for the localiser).
    encodings: Option<&'a [mnav_matcher::EncodedView]>,
}

/// Builds the graph and writes the map folder (bundle, frames, graph, simulator poses), then
/// registers the map.
fn finish(
    store: &Store,
    request: &BuildRequest,
    progress: &mut Progress,
    parts: MapParts,
    mut seconds: StageSeconds,
) -> Result<Option<i64>> {
    let id = request.recording.public.id;
    if !progress.report(0.8, "building the graph") {
        return Ok(None);
    }
    // The graph is built from the verified matches; the bundle keeps what the matcher reported
    // (only the pairs are copied for that, not the pointmaps).
    let reported = parts.run.pairs.clone();
    let dropped = parts.run.verify_matches(&mnav_core::VerifyOptions::default());
    tracing::info!("map of recording {id}: {dropped} matches failed the geometric verification");
    let built = PixelMap::build_timed(parts.run, &request.options);
    parts.run.pairs = reported;
    let (map, timings) = built?;
    seconds.insert(
        "graph".into(),
        timings.nodes + timings.intra + timings.merge + timings.csr,
    );
    if !progress.report(0.9, "writing the map") {
        return Ok(None);
    }
    let t = Instant::now();
    let dir = store.new_map_dir(progress.job.id)?;
    // MASt3R's pointmaps are at the model size, not the camera's: the recorded intrinsics do not
    // apply to them.
    let intrinsics = match parts.matcher {
        MapMatcher::Oracle | MapMatcher::Rgbd => {
            request.recording.intrinsics.map(|k| mnav_bundle::Intrinsics {
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
            })
        }
        MapMatcher::Mast3r => None,
    };
    mnav_bundle::write_teach_bundle(&dir, parts.run, None, intrinsics)?;
    for (i, (rgb, w, h)) in parts.images.iter().enumerate() {
        mnav_bundle::write_frame_png(&dir, i as u32, *w, *h, rgb)?;
    }
    if let Some(poses) = parts.poses_json {
        mnav_core::atomic_write::write_atomic(&dir.join(POSES_FILE), poses)?;
    }
    if let Some(prepared) = parts.features {
        for (i, p) in prepared.iter().enumerate() {
            let size = p.image.size();
            let depth = mnav_core::DepthImage::from_metres(size, p.image.depth().to_vec())?;
            mnav_bundle::write_depth_png(&dir, i as u32, &depth)?;
        }
        let features: Vec<mnav_rgbd::Features> = prepared.iter().map(|p| p.features.clone()).collect();
        mnav_core::atomic_write::write_atomic(
            &dir.join(FEATURES_FILE),
            &mnav_rgbd::encode_features(&features),
        )?;
    }
    if let Some(encodings) = parts.encodings {
        std::fs::create_dir_all(dir.join(mnav_nav::mast3r::ENCODINGS_DIR))?;
        for (i, e) in encodings.iter().enumerate() {
            mnav_core::atomic_write::write_atomic(
                &mnav_nav::mast3r::encoding_file(&dir, i),
                &e.to_f16_safetensors()?,
            )?;
        }
    }
    let bytes = map.save(&dir.join(MAP_FILE), &format!("recording {id}"))?;
    seconds.insert("write".into(), t.elapsed().as_secs_f64());
    let info = MapInfo {
        id: 0,
        name: request.name.clone(),
        recording: id,
        created_at: now(),
        frames: parts.run.pointmaps.len() as u32,
        nodes: map.node_count() as u64,
        edges: map.edge_count() as u64,
        bytes,
        camera: parts.size,
        matcher: parts.matcher,
        seconds,
    };
    if progress.cancel.load(Ordering::Relaxed) {
        return Ok(None);
    }
    Ok(Some(store.insert_map(&info, &dir)?))
}

/// `poses.json` of a simulated map.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SimMapPoses {
    pub sim: SimRecordingInfo,
    pub poses: Vec<[f32; 3]>,
}

/// A map loaded for goals and navigation.
#[derive(Debug)]
pub struct LoadedMap {
    pub row: MapRow,
    pub map: PixelMap,
    pub source: MapSource,
    /// The RGB-D matcher's map frames (colour, depth, features) of a map it built.
    pub rgbd: Option<mnav_nav::rgbd::RgbdMap>,
}

/// What a map was built from.
#[derive(Debug)]
pub enum MapSource {
    /// The simulator: frames re-rendered (with depth and instances, for the oracle) at the recorded
    /// poses, and the teach run.
    Sim {
        recording: TeachRecording,
        config: TeachConfig,
        scene: Arc<Scene>,
        scene_source: String,
    },
    /// A real robot's frames at MASt3R's input size (RGB, width, height) and the teach run.
    Images {
        run: TeachRun,
        images: Vec<(Vec<u8>, u32, u32)>,
    },
}

impl LoadedMap {
    pub fn load(row: MapRow, scenes: &SceneCache) -> Result<Self> {
        let dir = &row.dir;
        let (map, _) = PixelMap::load(&dir.join(MAP_FILE))?;
        let bundle = mnav_bundle::load_teach_bundle(dir)?;
        let frame_count = bundle.run.pointmaps.len();
        let rgbd_of = |images: &[(Vec<u8>, u32, u32)]| match row.public.matcher {
            MapMatcher::Rgbd => {
                load_rgbd_frames(dir, bundle.intrinsics.as_ref(), images, &bundle.run.pairs).map(Some)
            }
            _ => Ok(None),
        };
        let poses_path = dir.join(POSES_FILE);
        if !poses_path.exists() {
            // Read once: MASt3R's localiser and the RGB-D matcher's frames both start from them.
            let images = read_map_images(dir, frame_count)?;
            let rgbd = rgbd_of(&images)?;
            return Ok(Self {
                row,
                map,
                source: MapSource::Images {
                    run: bundle.run,
                    images,
                },
                rgbd,
            });
        }
        let text = std::fs::read(&poses_path).with_context(|| poses_path.display().to_string())?;
        let sim: SimMapPoses =
            serde_json::from_slice(&text).with_context(|| format!("{}", poses_path.display()))?;
        if sim.poses.len() != bundle.run.pointmaps.len() {
            bail!(
                "{}: {} poses for {} frames",
                poses_path.display(),
                sim.poses.len(),
                bundle.run.pointmaps.len()
            );
        }
        let scene = scenes.get(&sim.sim.scene)?;
        let config = sim_teach_config(&sim.sim, row.public.camera);
        let poses: Vec<Pose2> = sim.poses.iter().map(|&[x, z, yaw]| Pose2 { x, z, yaw }).collect();
        let frames = render_keyframes(&scene, &poses, &config, &mut |_, _| true).unwrap_or_default();
        // The re-rendered frames serve goal clicks (their instances); the RGB-D matcher matches
        // the recorded ones.
        let rgbd = match row.public.matcher {
            MapMatcher::Rgbd => rgbd_of(&read_map_images(dir, frame_count)?)?,
            _ => None,
        };
        Ok(Self {
            row,
            map,
            source: MapSource::Sim {
                recording: TeachRecording {
                    poses,
                    frames,
                    run: bundle.run,
                    goal: None,
                    goal_instance: None,
                },
                config,
                scene,
                scene_source: sim.sim.scene.clone(),
            },
            rgbd,
        })
    }

    /// The teach run (pointmaps, confidences, matches) the map was built from.
    pub fn run(&self) -> &TeachRun {
        match &self.source {
            MapSource::Sim { recording, .. } => &recording.run,
            MapSource::Images { run, .. } => run,
        }
    }

    /// The goal region for a click at `(x, y)` in map frame `frame`: the clicked object's pixels
    /// (simulated maps know their objects), or the valid pixels within [`DISC_RADIUS`] of the click.
    pub fn goal_region(&self, frame: u32, x: u32, y: u32) -> Result<(Goal, &'static str)> {
        let size = self.row.public.camera;
        let frames = self.run().pointmaps.len();
        let Some(pointmap) = self.run().pointmaps.get(frame as usize) else {
            bail!(
                "map {} has frames 0..{frames}; no frame {frame}",
                self.row.public.id
            );
        };
        if x >= size.width || y >= size.height {
            bail!(
                "pixel ({x}, {y}) is outside the {}x{} frame",
                size.width,
                size.height
            );
        }
        let valid = |p: Pixel| pointmap.get(p).is_some();
        let object = match &self.source {
            MapSource::Sim { recording, scene, .. } => {
                recording.frames.get(frame as usize).and_then(|rendered| {
                    let instance = rendered.instance[y as usize * size.width as usize + x as usize];
                    is_object(scene, instance).then(|| object_pixels(rendered, instance))
                })
            }
            MapSource::Images { .. } => None,
        };
        let (pixels, kind) = match object {
            Some(pixels) => (
                pixels.into_iter().filter(|p| valid(*p)).collect::<Vec<_>>(),
                "object",
            ),
            None => (
                disc_pixels(size, x, y)
                    .into_iter()
                    .filter(|p| valid(*p))
                    .collect(),
                "disc",
            ),
        };
        if pixels.is_empty() {
            bail!(
                "nothing with a 3D point near ({x}, {y}) in frame {frame}: click on an object or the floor"
            );
        }
        Ok((Goal { frame, pixels }, kind))
    }
}

fn object_pixels(frame: &Frame, instance: u32) -> Vec<Pixel> {
    let w = frame.width as usize;
    frame
        .instance
        .iter()
        .enumerate()
        .filter(|(_, id)| **id == instance)
        .map(|(i, _)| Pixel {
            x: (i % w) as u32,
            y: (i / w) as u32,
        })
        .collect()
}

fn disc_pixels(size: ImageSize, x: u32, y: u32) -> Vec<Pixel> {
    let r = DISC_RADIUS;
    let mut out = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            let (px, py) = (i64::from(x) + dx, i64::from(y) + dy);
            if dx * dx + dy * dy <= r * r
                && (0..i64::from(size.width)).contains(&px)
                && (0..i64::from(size.height)).contains(&py)
            {
                out.push(Pixel {
                    x: px as u32,
                    y: py as u32,
                });
            }
        }
    }
    out
}

/// `[x_min, y_min, x_max, y_max]` of a region.
pub fn bbox(pixels: &[Pixel]) -> [u32; 4] {
    pixels.iter().fold([u32::MAX, u32::MAX, 0, 0], |b, p| {
        [b[0].min(p.x), b[1].min(p.y), b[2].max(p.x), b[3].max(p.y)]
    })
}

/// The build options of a request, checked.
pub fn build_options(intra: Option<&str>, subsample: Option<u32>) -> Result<BuildOptions> {
    let intra = match intra {
        None => IntraStrategy::Emst,
        Some(s) => s
            .parse::<IntraStrategy>()
            .map_err(|e| anyhow!("intra: {e} (emst, delaunay or exhaustive)"))?,
    };
    let subsample = subsample.unwrap_or(10);
    if !(1..=1000).contains(&subsample) {
        bail!("subsample must be 1 to 1000, got {subsample}");
    }
    Ok(BuildOptions {
        intra,
        subsample: subsample as usize,
        ..BuildOptions::default()
    })
}
