//! Teach bundles: the folder a teach run is stored in (see `shared/design/FORMATS.md`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use mnav_core::{Goal, ImageSize, PairMatches, Pointmap, TeachRun};
use serde::{Deserialize, Serialize};

use crate::BundleError;
use crate::atomic::write_atomically;
use crate::goal::{check_goal, parse_goal, write_goal};
use crate::layout::{
    ArraySpec, CONFIDENCE_FOLDER, GOAL_FILE, MATCH_FOLDER, META_FILE, PAIR_FILE_PATTERN, POINTMAP_FOLDER,
    checked_array, checked_pixel, create_folder, decode_match_rows, decode_points, encode_match_rows,
    first_missing_frame, frame_file_name, json_object, not_a_file, pair_file_name, parse_pair_file_name,
    prepare_empty_folder, read_optional, read_required, scan_folder, scan_frame_folder,
};
use crate::npy::{NpyElement, write_npy};

/// The `meta.json` version this build reads and writes.
pub const BUNDLE_VERSION: u32 = 1;

/// Pinhole camera intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// `meta.json` as stored. Unknown fields are refused, so that a misspelt optional field (`"Fx"`) is not
/// silently dropped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleMeta {
    pub version: u32,
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fx: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fy: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cx: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cy: Option<f64>,
}

impl BundleMeta {
    /// Meta of a current-version bundle.
    pub fn new(size: ImageSize, frames: u32, intrinsics: Option<Intrinsics>) -> Self {
        Self {
            version: BUNDLE_VERSION,
            width: size.width,
            height: size.height,
            frames,
            fx: intrinsics.map(|k| k.fx),
            fy: intrinsics.map(|k| k.fy),
            cx: intrinsics.map(|k| k.cx),
            cy: intrinsics.map(|k| k.cy),
        }
    }

    pub fn image_size(&self) -> ImageSize {
        ImageSize::new(self.width, self.height)
    }

    /// Checks the rules of a version-1 meta (version, sizes at least 1, intrinsics all or none, and
    /// positive focal lengths) and returns the intrinsics. `path` names the file in errors.
    pub fn validate(&self, path: &Path) -> Result<Option<Intrinsics>, BundleError> {
        let invalid = |rule: String| BundleError::InvalidValue {
            path: path.to_path_buf(),
            rule,
        };
        if self.version != BUNDLE_VERSION {
            return Err(BundleError::MetaVersion {
                path: path.to_path_buf(),
                found: self.version.to_string(),
                supported: BUNDLE_VERSION,
            });
        }
        for (name, value) in [
            ("width", self.width),
            ("height", self.height),
            ("frames", self.frames),
        ] {
            if value == 0 {
                return Err(invalid(format!("\"{name}\" must be at least 1, found 0")));
            }
        }
        let fields = [("fx", self.fx), ("fy", self.fy), ("cx", self.cx), ("cy", self.cy)];
        let given: Vec<&str> = fields
            .iter()
            .filter(|(_, v)| v.is_some())
            .map(|(name, _)| *name)
            .collect();
        let (Some(fx), Some(fy), Some(cx), Some(cy)) = (self.fx, self.fy, self.cx, self.cy) else {
            if given.is_empty() {
                return Ok(None);
            }
            return Err(invalid(format!(
                "intrinsics fx, fy, cx and cy must be given together or not at all, found only {}",
                given.join(", ")
            )));
        };
        let intrinsics = Intrinsics { fx, fy, cx, cy };
        check_intrinsics(&intrinsics).map_err(invalid)?;
        Ok(Some(intrinsics))
    }
}

fn check_intrinsics(k: &Intrinsics) -> Result<(), String> {
    for (name, value) in [("fx", k.fx), ("fy", k.fy)] {
        if !(value.is_finite() && value > 0.0) {
            return Err(format!(
                "\"{name}\" must be a positive finite focal length, found {value}"
            ));
        }
    }
    for (name, value) in [("cx", k.cx), ("cy", k.cy)] {
        if !value.is_finite() {
            return Err(format!("\"{name}\" must be finite, found {value}"));
        }
    }
    Ok(())
}

/// A loaded teach bundle.
#[derive(Debug, Clone)]
pub struct TeachBundle {
    pub meta: BundleMeta,
    /// Pointmaps of frames `0..frames`, confidences (all frames or none), pairs sorted by `(A, B)`.
    pub run: TeachRun,
    pub goal: Option<Goal>,
    pub intrinsics: Option<Intrinsics>,
}

/// Loads and checks a teach bundle folder. Every rule of the format is checked; the first violation
/// is returned, naming the file and the rule. Optional parts: `conf/` (all frames or none),
/// `matches/` (absent means no pairs), `goal.json`, intrinsics in `meta.json`; `frames/` is not read.
pub fn load_teach_bundle(dir: &Path) -> Result<TeachBundle, BundleError> {
    let meta_path = dir.join(META_FILE);
    let meta = read_meta(&meta_path)?;
    let intrinsics = meta.validate(&meta_path)?;

    let pointmaps = load_pointmaps(dir, &meta)?;
    let confidences = load_confidences(dir, &meta)?;
    let pairs = load_pairs(dir, &meta)?;

    let goal_path = dir.join(GOAL_FILE);
    let goal = match read_optional(&goal_path)? {
        Some(bytes) => {
            let goal = parse_goal(&goal_path, &bytes)?;
            check_goal(&goal_path, &goal, meta.frames, meta.image_size())?;
            Some(goal)
        }
        None => None,
    };

    let run = TeachRun {
        pointmaps,
        confidences,
        pairs,
    };
    // The checks above cover TeachRun's invariants; this guards against the two drifting apart.
    run.validate().map_err(|source| BundleError::InvalidRun {
        path: dir.to_path_buf(),
        source,
    })?;
    Ok(TeachBundle {
        meta,
        run,
        goal,
        intrinsics,
    })
}

/// Parses `meta.json`, reporting an unsupported version before any other field problem (a newer
/// version may have other fields).
fn read_meta(path: &Path) -> Result<BundleMeta, BundleError> {
    let bytes = read_required(path, || "every teach bundle starts with meta.json".into())?;
    let object = json_object(path, &bytes)?;
    if let Some(version) = object.get("version")
        && version.as_u64() != Some(u64::from(BUNDLE_VERSION))
    {
        return Err(BundleError::MetaVersion {
            path: path.to_path_buf(),
            found: version.to_string(),
            supported: BUNDLE_VERSION,
        });
    }
    serde_json::from_slice(&bytes).map_err(|source| BundleError::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn every_frame_rule(meta: &BundleMeta, folder: &str) -> String {
    format!(
        "meta.json says frames = {}, so {folder}/NNNNNN.npy must exist for every frame 0..={}",
        meta.frames,
        meta.frames.saturating_sub(1)
    )
}

fn load_pointmaps(dir: &Path, meta: &BundleMeta) -> Result<Vec<Pointmap>, BundleError> {
    let folder = dir.join(POINTMAP_FOLDER);
    let size = meta.image_size();
    let present = scan_frame_folder(&folder, meta.frames)?.unwrap_or_default();
    if let Some(first_missing) = first_missing_frame(&present, meta.frames) {
        return Err(BundleError::MissingFile {
            path: folder.join(frame_file_name(first_missing)),
            rule: every_frame_rule(meta, POINTMAP_FOLDER),
        });
    }
    (0..meta.frames)
        .map(|frame| read_pointmap(&folder, frame, size, &every_frame_rule(meta, POINTMAP_FOLDER)))
        .collect()
}

fn read_pointmap(folder: &Path, frame: u32, size: ImageSize, rule: &str) -> Result<Pointmap, BundleError> {
    let path = folder.join(frame_file_name(frame));
    let file = read_required(&path, || rule.to_string())?;
    let (_, data) = checked_array(&path, &file, &ArraySpec::pointmap(size))?;
    Pointmap::new(size, decode_points(data)).map_err(|source| BundleError::InvalidRun { path, source })
}

/// Reads and checks only a bundle's `meta.json` (for tools that need a few frames, not all).
pub fn load_bundle_meta(dir: &Path) -> Result<BundleMeta, BundleError> {
    let meta_path = dir.join(META_FILE);
    let meta = read_meta(&meta_path)?;
    meta.validate(&meta_path)?;
    Ok(meta)
}

/// Reads one frame's pointmap, checked to be float32 (H, W, 3) of `size`.
pub fn load_frame_pointmap(dir: &Path, frame: u32, size: ImageSize) -> Result<Pointmap, BundleError> {
    read_pointmap(
        &dir.join(POINTMAP_FOLDER),
        frame,
        size,
        "every frame of a bundle has a pointmap",
    )
}

fn load_confidences(dir: &Path, meta: &BundleMeta) -> Result<Vec<Vec<f32>>, BundleError> {
    let folder = dir.join(CONFIDENCE_FOLDER);
    let Some(present) = scan_frame_folder(&folder, meta.frames)? else {
        return Ok(Vec::new());
    };
    if present.is_empty() {
        return Ok(Vec::new());
    }
    if let Some(first_missing) = first_missing_frame(&present, meta.frames) {
        return Err(BundleError::PartialConfidences {
            path: folder.join(frame_file_name(first_missing)),
            present: present.len(),
            frames: meta.frames,
        });
    }
    let spec = ArraySpec::confidence(meta.image_size());
    let mut confidences = Vec::with_capacity(meta.frames as usize);
    for frame in 0..meta.frames {
        let path = folder.join(frame_file_name(frame));
        let file = read_required(&path, || every_frame_rule(meta, CONFIDENCE_FOLDER))?;
        let (_, data) = checked_array(&path, &file, &spec)?;
        confidences.push(f32::decode_le(data));
    }
    Ok(confidences)
}

fn load_pairs(dir: &Path, meta: &BundleMeta) -> Result<Vec<PairMatches>, BundleError> {
    let Some(entries) = scan_folder(&dir.join(MATCH_FOLDER))? else {
        return Ok(Vec::new());
    };
    let size = meta.image_size();
    let spec = ArraySpec::match_rows();
    let mut pairs = Vec::with_capacity(entries.len());
    for entry in entries {
        let path = entry.path;
        let Some((frame_a, frame_b)) = entry.name.as_deref().and_then(parse_pair_file_name) else {
            return Err(BundleError::UnexpectedFile {
                path,
                pattern: PAIR_FILE_PATTERN,
            });
        };
        if !entry.is_file {
            return Err(not_a_file(path));
        }
        if frame_a >= frame_b {
            return Err(BundleError::PairOrder {
                path,
                frame_a,
                frame_b,
            });
        }
        if frame_b >= meta.frames {
            return Err(BundleError::FrameOutOfRange {
                path,
                what: "frame B",
                frame: frame_b,
                frames: meta.frames,
            });
        }
        let file = read_required(&path, || "it disappeared while the bundle was being read".into())?;
        let (_, data) = checked_array(&path, &file, &spec)?;
        let rows = decode_match_rows(data);
        let mut matches = Vec::with_capacity(rows.len());
        for (row, [x_a, y_a, x_b, y_b]) in rows.into_iter().enumerate() {
            let pixel_a = checked_pixel(&path, row, "pixel A (x_a, y_a)", x_a, y_a, size)?;
            let pixel_b = checked_pixel(&path, row, "pixel B (x_b, y_b)", x_b, y_b, size)?;
            matches.push((pixel_a, pixel_b));
        }
        pairs.push(PairMatches {
            frame_a,
            frame_b,
            matches,
        });
    }
    pairs.sort_by_key(|pair| (pair.frame_a, pair.frame_b));
    Ok(pairs)
}

/// Writes a teach bundle into `dir` (created if needed; it must be empty). The run, goal and
/// intrinsics are checked first against the same rules the loader applies, so what is written loads
/// back equal. `meta.json` is written last: an interrupted write leaves a folder that does not load.
pub fn write_teach_bundle(
    dir: &Path,
    run: &TeachRun,
    goal: Option<&Goal>,
    intrinsics: Option<Intrinsics>,
) -> Result<(), BundleError> {
    run.validate().map_err(|source| BundleError::InvalidRun {
        path: dir.to_path_buf(),
        source,
    })?;
    let meta_path = dir.join(META_FILE);
    let invalid = |path: PathBuf, rule: String| BundleError::InvalidValue { path, rule };
    let Some(size) = run.image_size() else {
        return Err(invalid(meta_path, "a teach run needs at least one frame".into()));
    };
    let frames = u32::try_from(run.frame_count()).map_err(|_| {
        invalid(
            meta_path.clone(),
            format!("{} frames do not fit in 32 bits", run.frame_count()),
        )
    })?;
    let meta = BundleMeta::new(size, frames, intrinsics);
    meta.validate(&meta_path)?;

    let mut pair_names = BTreeSet::new();
    for pair in &run.pairs {
        let path = dir
            .join(MATCH_FOLDER)
            .join(pair_file_name(pair.frame_a, pair.frame_b));
        if pair.frame_a >= pair.frame_b {
            return Err(BundleError::PairOrder {
                path,
                frame_a: pair.frame_a,
                frame_b: pair.frame_b,
            });
        }
        if !pair_names.insert((pair.frame_a, pair.frame_b)) {
            return Err(invalid(path, "the run holds this pair more than once".into()));
        }
    }
    if let Some(goal) = goal {
        check_goal(&dir.join(GOAL_FILE), goal, frames, size)?;
    }

    prepare_empty_folder(dir)?;
    let pointmap_folder = dir.join(POINTMAP_FOLDER);
    create_folder(&pointmap_folder)?;
    let pointmap_shape = [size.height as usize, size.width as usize, 3];
    for (frame, pointmap) in (0..frames).zip(&run.pointmaps) {
        let path = pointmap_folder.join(frame_file_name(frame));
        write_npy(&path, &pointmap_shape, pointmap.points().as_flattened())?;
    }
    if !run.confidences.is_empty() {
        let confidence_folder = dir.join(CONFIDENCE_FOLDER);
        create_folder(&confidence_folder)?;
        for (frame, confidence) in (0..frames).zip(&run.confidences) {
            let path = confidence_folder.join(frame_file_name(frame));
            write_npy(&path, &pointmap_shape[..2], confidence)?;
        }
    }
    let match_folder = dir.join(MATCH_FOLDER);
    create_folder(&match_folder)?;
    for pair in &run.pairs {
        let path = match_folder.join(pair_file_name(pair.frame_a, pair.frame_b));
        let rows = encode_match_rows(&path, &pair.matches)?;
        write_npy(&path, &[pair.matches.len(), 4], &rows)?;
    }
    if let Some(goal) = goal {
        write_goal(&dir.join(GOAL_FILE), goal)?;
    }
    let mut meta_bytes = serde_json::to_vec_pretty(&meta).map_err(|source| BundleError::Json {
        path: meta_path.clone(),
        source,
    })?;
    meta_bytes.push(b'\n');
    write_atomically(&meta_path, &meta_bytes)
}

#[cfg(test)]
mod tests;
