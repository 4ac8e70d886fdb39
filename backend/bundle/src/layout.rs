//! File names, folder scans and array expectations shared by teach bundles and queries.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

use mnav_core::{ImageSize, Pixel, Point3};

use crate::BundleError;
use crate::npy::{self, ElementType, NpyHeader};

/// `meta.json` of a teach bundle.
pub const META_FILE: &str = "meta.json";
/// `goal.json` of a teach bundle (optional).
pub const GOAL_FILE: &str = "goal.json";
/// Folder of per-frame pointmaps, `float32 (H, W, 3)`.
pub const POINTMAP_FOLDER: &str = "pointmaps";
/// Folder of optional per-frame confidences, `float32 (H, W)`.
pub const CONFIDENCE_FOLDER: &str = "conf";
/// Folder of match files (of pairs in a teach bundle, of reference frames in a query).
pub const MATCH_FOLDER: &str = "matches";
/// A query's own folder inside the folder given to [`crate::load_query`].
pub const QUERY_FOLDER: &str = "query";
/// The query image's pointmap inside the query folder.
pub const QUERY_POINTMAP_FILE: &str = "pointmap.npy";

pub(crate) const FRAME_FILE_PATTERN: &str = "NNNNNN.npy (the frame index, zero-padded to 6 digits)";
pub(crate) const PAIR_FILE_PATTERN: &str =
    "AAAAAA_BBBBBB.npy (two frame indices, each zero-padded to 6 digits)";

/// `000042.npy`: the file of frame 42 in `pointmaps/`, `conf/` or a query's `matches/`.
pub fn frame_file_name(frame: u32) -> String {
    format!("{frame:06}.npy")
}

/// `000003_000007.npy`: the match file of frames 3 and 7 in a bundle's `matches/`.
pub fn pair_file_name(frame_a: u32, frame_b: u32) -> String {
    format!("{frame_a:06}_{frame_b:06}.npy")
}

/// A frame index written exactly as [`frame_file_name`] writes it (so `0000042` or `42` are refused).
fn parse_frame_index(digits: &str) -> Option<u32> {
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let frame: u32 = digits.parse().ok()?;
    (format!("{frame:06}") == digits).then_some(frame)
}

pub(crate) fn parse_frame_file_name(name: &str) -> Option<u32> {
    parse_frame_index(name.strip_suffix(".npy")?)
}

pub(crate) fn parse_pair_file_name(name: &str) -> Option<(u32, u32)> {
    let (a, b) = name.strip_suffix(".npy")?.split_once('_')?;
    Some((parse_frame_index(a)?, parse_frame_index(b)?))
}

/// One entry of a scanned folder.
pub(crate) struct FolderEntry {
    /// `None` when the name is not valid UTF-8 (it then matches no pattern).
    pub name: Option<String>,
    pub path: PathBuf,
    pub is_file: bool,
}

/// The entries of a folder sorted by name, or `None` when the folder does not exist.
pub(crate) fn scan_folder(folder: &Path) -> Result<Option<Vec<FolderEntry>>, BundleError> {
    let io_error = |source| BundleError::Io {
        path: folder.to_path_buf(),
        source,
    };
    let entries = match fs::read_dir(folder) {
        Ok(entries) => entries,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(error) => return Err(io_error(error)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(io_error)?;
        let path = entry.path();
        out.push(FolderEntry {
            name: entry.file_name().into_string().ok(),
            is_file: path.is_file(),
            path,
        });
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(Some(out))
}

/// Which frames of `0..frames` have a file in a per-frame folder (`pointmaps/`, `conf/`); `None` when
/// the folder does not exist. Any other entry — a name off the pattern, a frame index past `frames`,
/// a sub-folder — is refused. Nothing is sized from `frames`, so a wild `meta.json` allocates nothing.
pub(crate) fn scan_frame_folder(folder: &Path, frames: u32) -> Result<Option<BTreeSet<u32>>, BundleError> {
    let Some(entries) = scan_folder(folder)? else {
        return Ok(None);
    };
    let mut present = BTreeSet::new();
    for entry in entries {
        let Some(frame) = entry.name.as_deref().and_then(parse_frame_file_name) else {
            return Err(BundleError::UnexpectedFile {
                path: entry.path,
                pattern: FRAME_FILE_PATTERN,
            });
        };
        if !entry.is_file {
            return Err(not_a_file(entry.path));
        }
        if frame >= frames {
            return Err(BundleError::FrameOutOfRange {
                path: entry.path,
                what: "frame",
                frame,
                frames,
            });
        }
        present.insert(frame);
    }
    Ok(Some(present))
}

/// The first frame of `0..frames` without a file, if any. Takes at most `present.len() + 1` steps.
pub(crate) fn first_missing_frame(present: &BTreeSet<u32>, frames: u32) -> Option<u32> {
    (0..frames).find(|frame| !present.contains(frame))
}

pub(crate) fn not_a_file(path: PathBuf) -> BundleError {
    BundleError::InvalidValue {
        path,
        rule: "expected a file, found a folder or other entry".into(),
    }
}

/// Parses a JSON file that must hold one object (serde would otherwise also accept a struct written as
/// an array). The caller deserializes its own type from the same bytes, so that errors keep their line
/// and column.
pub(crate) fn json_object(
    path: &Path,
    bytes: &[u8],
) -> Result<serde_json::Map<String, serde_json::Value>, BundleError> {
    match serde_json::from_slice(bytes) {
        Ok(serde_json::Value::Object(object)) => Ok(object),
        Ok(other) => Err(BundleError::InvalidValue {
            path: path.to_path_buf(),
            rule: format!("must hold a JSON object {{...}}, found {}", json_kind(&other)),
        }),
        Err(source) => Err(BundleError::Json {
            path: path.to_path_buf(),
            source,
        }),
    }
}

fn json_kind(value: &serde_json::Value) -> &'static str {
    match value {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// One dimension of an expected array shape.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Dim {
    Exactly(usize),
    /// Any length; the name is what messages call it (`N`, `H`).
    Any(&'static str),
}

/// The dtype and shape a file must hold, e.g. `float32 (240, 320, 3)` or `int32 (N, 4)`.
#[derive(Debug, Clone)]
pub(crate) struct ArraySpec {
    pub element: ElementType,
    pub dims: Vec<Dim>,
}

impl ArraySpec {
    pub fn pointmap(size: ImageSize) -> Self {
        Self {
            element: ElementType::Float32,
            dims: vec![
                Dim::Exactly(size.height as usize),
                Dim::Exactly(size.width as usize),
                Dim::Exactly(3),
            ],
        }
    }

    pub fn confidence(size: ImageSize) -> Self {
        Self {
            element: ElementType::Float32,
            dims: vec![
                Dim::Exactly(size.height as usize),
                Dim::Exactly(size.width as usize),
            ],
        }
    }

    pub fn any_pointmap() -> Self {
        Self {
            element: ElementType::Float32,
            dims: vec![Dim::Any("H"), Dim::Any("W"), Dim::Exactly(3)],
        }
    }

    pub fn match_rows() -> Self {
        Self {
            element: ElementType::Int32,
            dims: vec![Dim::Any("N"), Dim::Exactly(4)],
        }
    }

    fn accepts(&self, header: &NpyHeader) -> bool {
        header.element_type() == Some(self.element)
            && header.shape.len() == self.dims.len()
            && self
                .dims
                .iter()
                .zip(&header.shape)
                .all(|(dim, &found)| match dim {
                    Dim::Exactly(expected) => *expected == found,
                    Dim::Any(_) => true,
                })
    }

    fn describe(&self) -> String {
        let dims: Vec<String> = self
            .dims
            .iter()
            .map(|dim| match dim {
                Dim::Exactly(n) => n.to_string(),
                Dim::Any(name) => (*name).to_string(),
            })
            .collect();
        let trailing_comma = if dims.len() == 1 { "," } else { "" };
        format!("{} ({}{trailing_comma})", self.element.name(), dims.join(", "))
    }
}

/// Parses a file's header, checks dtype and shape against `spec`, and returns the header and the
/// complete data bytes.
pub(crate) fn checked_array<'a>(
    path: &Path,
    file: &'a [u8],
    spec: &ArraySpec,
) -> Result<(NpyHeader, &'a [u8]), BundleError> {
    let npy_error = |source| BundleError::Npy {
        path: path.to_path_buf(),
        source,
    };
    let header = npy::parse_header(file).map_err(npy_error)?;
    if !spec.accepts(&header) {
        return Err(BundleError::ArrayLayout {
            path: path.to_path_buf(),
            expected: spec.describe(),
            found: header.describe(),
        });
    }
    let data = npy::data_bytes(&header, file).map_err(npy_error)?;
    Ok((header, data))
}

/// Reads a file that must exist; a missing one is reported with `rule`.
pub(crate) fn read_required(path: &Path, rule: impl FnOnce() -> String) -> Result<Vec<u8>, BundleError> {
    match fs::read(path) {
        Ok(bytes) => Ok(bytes),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Err(BundleError::MissingFile {
            path: path.to_path_buf(),
            rule: rule(),
        }),
        Err(source) => Err(BundleError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// Reads a file that may be absent.
pub(crate) fn read_optional(path: &Path) -> Result<Option<Vec<u8>>, BundleError> {
    match fs::read(path) {
        Ok(bytes) => Ok(Some(bytes)),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(BundleError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// `(H, W, 3)` little-endian float32 data as points, in one pass.
pub(crate) fn decode_points(data: &[u8]) -> Vec<Point3> {
    data.as_chunks::<12>()
        .0
        .iter()
        .map(|[x0, x1, x2, x3, y0, y1, y2, y3, z0, z1, z2, z3]| {
            [
                f32::from_le_bytes([*x0, *x1, *x2, *x3]),
                f32::from_le_bytes([*y0, *y1, *y2, *y3]),
                f32::from_le_bytes([*z0, *z1, *z2, *z3]),
            ]
        })
        .collect()
}

/// `(N, 4)` little-endian int32 data as rows.
pub(crate) fn decode_match_rows(data: &[u8]) -> Vec<[i32; 4]> {
    data.as_chunks::<16>()
        .0
        .iter()
        .map(|row| {
            let (values, _) = row.as_chunks::<4>();
            let mut out = [0i32; 4];
            for (slot, bytes) in out.iter_mut().zip(values) {
                *slot = i32::from_le_bytes(*bytes);
            }
            out
        })
        .collect()
}

/// Row `row`'s pixel, checked against the image it belongs to. `label` names the columns in messages,
/// e.g. `pixel A (x_a, y_a)`.
pub(crate) fn checked_pixel(
    path: &Path,
    row: usize,
    label: &str,
    x: i32,
    y: i32,
    size: ImageSize,
) -> Result<Pixel, BundleError> {
    match (u32::try_from(x), u32::try_from(y)) {
        (Ok(px), Ok(py)) if size.contains(Pixel::new(px, py)) => Ok(Pixel::new(px, py)),
        _ => Err(BundleError::PixelOutOfImage {
            path: path.to_path_buf(),
            location: format!("row {row}: {label}"),
            x: x.into(),
            y: y.into(),
            width: size.width,
            height: size.height,
        }),
    }
}

/// Match pairs as `(N, 4)` int32 rows `[x_1, y_1, x_2, y_2]`, flattened.
pub(crate) fn encode_match_rows(path: &Path, matches: &[(Pixel, Pixel)]) -> Result<Vec<i32>, BundleError> {
    let coordinate = |value: u32| {
        i32::try_from(value).map_err(|_| BundleError::InvalidValue {
            path: path.to_path_buf(),
            rule: format!("pixel coordinate {value} does not fit in int32"),
        })
    };
    let mut rows = Vec::with_capacity(matches.len() * 4);
    for (first, second) in matches {
        rows.extend([
            coordinate(first.x)?,
            coordinate(first.y)?,
            coordinate(second.x)?,
            coordinate(second.y)?,
        ]);
    }
    Ok(rows)
}

/// Creates `folder` if needed and makes sure it is empty, so that no file of an earlier bundle can
/// be mistaken for part of the new one.
pub(crate) fn prepare_empty_folder(folder: &Path) -> Result<(), BundleError> {
    let io_error = |source| BundleError::Io {
        path: folder.to_path_buf(),
        source,
    };
    fs::create_dir_all(folder).map_err(io_error)?;
    if fs::read_dir(folder).map_err(io_error)?.next().is_some() {
        return Err(BundleError::FolderNotEmpty {
            path: folder.to_path_buf(),
        });
    }
    Ok(())
}

pub(crate) fn create_folder(folder: &Path) -> Result<(), BundleError> {
    fs::create_dir(folder).map_err(|source| BundleError::Io {
        path: folder.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_are_canonical() {
        assert_eq!(frame_file_name(42), "000042.npy");
        assert_eq!(frame_file_name(1_234_567), "1234567.npy");
        assert_eq!(pair_file_name(3, 7), "000003_000007.npy");
        assert_eq!(parse_frame_file_name("000042.npy"), Some(42));
        assert_eq!(parse_frame_file_name("1234567.npy"), Some(1_234_567));
        for bad in [
            "42.npy",
            "0000042.npy",
            "00004a.npy",
            "000042.NPY",
            "000042",
            "+00042.npy",
            ".000042.npy",
        ] {
            assert_eq!(parse_frame_file_name(bad), None, "{bad}");
        }
        assert_eq!(parse_pair_file_name("000003_000007.npy"), Some((3, 7)));
        for bad in [
            "000003-000007.npy",
            "3_7.npy",
            "000003_000007_000009.npy",
            "000003.npy",
        ] {
            assert_eq!(parse_pair_file_name(bad), None, "{bad}");
        }
    }

    #[test]
    fn spec_descriptions() {
        assert_eq!(
            ArraySpec::pointmap(ImageSize::new(320, 240)).describe(),
            "float32 (240, 320, 3)"
        );
        assert_eq!(
            ArraySpec::confidence(ImageSize::new(320, 240)).describe(),
            "float32 (240, 320)"
        );
        assert_eq!(ArraySpec::match_rows().describe(), "int32 (N, 4)");
        assert_eq!(ArraySpec::any_pointmap().describe(), "float32 (H, W, 3)");
    }

    #[test]
    fn decodes_points_and_rows() {
        let values = [1.0f32, 2.0, 3.0, f32::NAN, 5.0, -6.0];
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let points = decode_points(&bytes);
        assert_eq!(points.len(), 2);
        assert_eq!(points[0], [1.0, 2.0, 3.0]);
        assert!(points[1][0].is_nan());
        assert_eq!(points[1][2], -6.0);
        let rows = [1i32, -2, 3, 4, 5, 6, 7, i32::MAX];
        let bytes: Vec<u8> = rows.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(
            decode_match_rows(&bytes),
            vec![[1, -2, 3, 4], [5, 6, 7, i32::MAX]]
        );
    }
}
