//! Query folders: the repeat-time image's pointmap and its matches to map frames
//! (see `shared/design/FORMATS.md`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use mnav_core::{ImageSize, Pixel, Pointmap, Query, ReferenceMatches};

use crate::BundleError;
use crate::layout::{
    ArraySpec, MATCH_FOLDER, QUERY_FOLDER, QUERY_POINTMAP_FILE, checked_array, checked_pixel, create_folder,
    decode_match_rows, decode_points, encode_match_rows, frame_file_name, not_a_file, parse_frame_file_name,
    prepare_empty_folder, read_optional, read_required, scan_folder,
};
use crate::npy::{format_shape, write_npy};

const REFERENCE_FILE_PATTERN: &str = "RRRRRR.npy (the map frame index, zero-padded to 6 digits)";

/// The query folder `load_query` reads for `dir`: `dir/query/` when that is a folder, otherwise
/// `dir` itself. So both the folder that contains `query/` and the `query/` folder can be passed.
pub fn query_folder(dir: &Path) -> PathBuf {
    let nested = dir.join(QUERY_FOLDER);
    if nested.is_dir() {
        nested
    } else {
        dir.to_path_buf()
    }
}

/// Loads a query: `pointmap.npy` (float32 (H, W, 3)) and `matches/RRRRRR.npy` (int32 (N, 4) rows
/// `[x_q, y_q, x_r, y_r]`), from the folder [`query_folder`] picks. Query pixels are checked against the
/// query pointmap's size, map pixels against `map_size` when given (else only for being non-negative).
/// A missing `matches/` folder means no references. References are sorted by frame.
pub fn load_query(dir: &Path, map_size: Option<ImageSize>) -> Result<Query, BundleError> {
    let folder = query_folder(dir);
    let pointmap_path = folder.join(QUERY_POINTMAP_FILE);
    let Some(file) = read_optional(&pointmap_path)? else {
        if folder == dir {
            return Err(BundleError::QueryNotFound {
                path: dir.to_path_buf(),
            });
        }
        return Err(BundleError::MissingFile {
            path: pointmap_path,
            rule: "a query folder holds the query image's pointmap.npy".into(),
        });
    };
    let (header, data) = checked_array(&pointmap_path, &file, &ArraySpec::any_pointmap())?;
    let size = query_image_size(&pointmap_path, &header.shape)?;
    let pointmap = Pointmap::new(size, decode_points(data)).map_err(|source| BundleError::InvalidRun {
        path: pointmap_path.clone(),
        source,
    })?;

    let mut references = Vec::new();
    if let Some(entries) = scan_folder(&folder.join(MATCH_FOLDER))? {
        let spec = ArraySpec::match_rows();
        for entry in entries {
            let path = entry.path;
            let Some(frame) = entry.name.as_deref().and_then(parse_frame_file_name) else {
                return Err(BundleError::UnexpectedFile {
                    path,
                    pattern: REFERENCE_FILE_PATTERN,
                });
            };
            if !entry.is_file {
                return Err(not_a_file(path));
            }
            let file = read_required(&path, || "it disappeared while the query was being read".into())?;
            let (_, data) = checked_array(&path, &file, &spec)?;
            let rows = decode_match_rows(data);
            let mut matches = Vec::with_capacity(rows.len());
            for (row, [x_q, y_q, x_r, y_r]) in rows.into_iter().enumerate() {
                let query_pixel = checked_pixel(&path, row, "query pixel (x_q, y_q)", x_q, y_q, size)?;
                let map_pixel = map_pixel(&path, row, x_r, y_r, map_size)?;
                matches.push((query_pixel, map_pixel));
            }
            references.push(ReferenceMatches { frame, matches });
        }
    }
    references.sort_by_key(|reference| reference.frame);
    Ok(Query { pointmap, references })
}

fn query_image_size(path: &Path, shape: &[usize]) -> Result<ImageSize, BundleError> {
    let invalid = |rule| BundleError::InvalidValue {
        path: path.to_path_buf(),
        rule,
    };
    let (Some(height), Some(width)) = (shape.first(), shape.get(1)) else {
        return Err(invalid(format!(
            "query pointmap has shape {}, not (H, W, 3)",
            format_shape(shape)
        )));
    };
    let (Ok(height), Ok(width)) = (u32::try_from(*height), u32::try_from(*width)) else {
        return Err(invalid(format!(
            "query image {} is too large",
            format_shape(shape)
        )));
    };
    if width == 0 || height == 0 {
        return Err(invalid(format!(
            "query image must be at least 1x1 pixels, found shape {}",
            format_shape(shape)
        )));
    }
    Ok(ImageSize::new(width, height))
}

fn map_pixel(
    path: &Path,
    row: usize,
    x: i32,
    y: i32,
    map_size: Option<ImageSize>,
) -> Result<Pixel, BundleError> {
    const LABEL: &str = "map pixel (x_r, y_r)";
    if let Some(size) = map_size {
        return checked_pixel(path, row, LABEL, x, y, size);
    }
    match (u32::try_from(x), u32::try_from(y)) {
        (Ok(x), Ok(y)) => Ok(Pixel::new(x, y)),
        _ => Err(BundleError::InvalidValue {
            path: path.to_path_buf(),
            rule: format!("row {row}: {LABEL} = ({x}, {y}) has a negative coordinate"),
        }),
    }
}

/// Writes `query` as `dir/query/` (created if needed; it must be empty), so that
/// `load_query(dir, ..)` reads it back. Query pixels must lie in the query pointmap and each map frame
/// may appear once. `pointmap.npy` is written last: an interrupted write does not load.
pub fn write_query(dir: &Path, query: &Query) -> Result<(), BundleError> {
    let folder = dir.join(QUERY_FOLDER);
    let match_folder = folder.join(MATCH_FOLDER);
    let size = query.pointmap.size();
    let mut frames = BTreeSet::new();
    for reference in &query.references {
        let path = match_folder.join(frame_file_name(reference.frame));
        if !frames.insert(reference.frame) {
            return Err(BundleError::InvalidValue {
                path,
                rule: format!("the query matches map frame {} more than once", reference.frame),
            });
        }
        for (row, (query_pixel, _)) in reference.matches.iter().enumerate() {
            if !size.contains(*query_pixel) {
                return Err(BundleError::PixelOutOfImage {
                    path,
                    location: format!("row {row}: query pixel (x_q, y_q)"),
                    x: query_pixel.x.into(),
                    y: query_pixel.y.into(),
                    width: size.width,
                    height: size.height,
                });
            }
        }
    }

    prepare_empty_folder(&folder)?;
    create_folder(&match_folder)?;
    for reference in &query.references {
        let path = match_folder.join(frame_file_name(reference.frame));
        let rows = encode_match_rows(&path, &reference.matches)?;
        write_npy(&path, &[reference.matches.len(), 4], &rows)?;
    }
    let shape = [size.height as usize, size.width as usize, 3];
    write_npy(
        &folder.join(QUERY_POINTMAP_FILE),
        &shape,
        query.pointmap.points().as_flattened(),
    )
}

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;
    use crate::test_support::put_npy;

    const QUERY_SIZE: ImageSize = ImageSize::new(3, 2);
    const MAP_SIZE: ImageSize = ImageSize::new(5, 4);

    fn sample_query() -> Query {
        let points = (0..6)
            .map(|i| {
                if i == 2 {
                    [f32::NAN; 3]
                } else {
                    [i as f32, 0.0, 1.0]
                }
            })
            .collect();
        Query {
            pointmap: Pointmap::new(QUERY_SIZE, points).unwrap(),
            references: vec![
                ReferenceMatches {
                    frame: 4,
                    matches: vec![(Pixel::new(2, 1), Pixel::new(4, 3))],
                },
                ReferenceMatches {
                    frame: 1_000_000,
                    matches: vec![],
                },
                ReferenceMatches {
                    frame: 7,
                    matches: vec![(Pixel::new(0, 0), Pixel::new(0, 0)); 3],
                },
            ],
        }
    }

    fn same_query(a: &Query, b: &Query) -> bool {
        let bits = |q: &Query| {
            q.pointmap
                .points()
                .iter()
                .map(|p| p.map(f32::to_bits))
                .collect::<Vec<_>>()
        };
        a.pointmap.size() == b.pointmap.size() && bits(a) == bits(b) && a.references == b.references
    }

    /// A written sample query, and the path of its `query/` folder.
    fn written() -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        write_query(dir.path(), &sample_query()).unwrap();
        let folder = dir.path().join("query");
        (dir, folder)
    }

    fn refusal(dir: &Path, map_size: Option<ImageSize>) -> String {
        load_query(dir, map_size).unwrap_err().to_string()
    }

    #[test]
    fn round_trips_from_either_folder() {
        let (dir, folder) = written();
        let mut expected = sample_query();
        expected.references.sort_by_key(|r| r.frame);
        for path in [dir.path(), folder.as_path()] {
            let query = load_query(path, Some(MAP_SIZE)).unwrap();
            assert!(same_query(&query, &expected), "{}", path.display());
            assert_eq!(
                query.references.iter().map(|r| r.frame).collect::<Vec<_>>(),
                [4, 7, 1_000_000]
            );
        }
        assert!(folder.join("matches/000004.npy").is_file());
        assert!(folder.join("matches/1000000.npy").is_file());
    }

    #[test]
    fn no_matches_folder_means_no_references() {
        let (dir, folder) = written();
        fs::remove_dir_all(folder.join("matches")).unwrap();
        assert!(load_query(dir.path(), None).unwrap().references.is_empty());
    }

    #[test]
    fn refuses_a_folder_without_a_query() {
        let dir = tempfile::tempdir().unwrap();
        let error = refusal(dir.path(), None);
        assert!(
            error.contains("no query found: expected query/pointmap.npy or pointmap.npy"),
            "{error}"
        );
        fs::create_dir(dir.path().join("query")).unwrap();
        let error = refusal(dir.path(), None);
        assert!(error.contains("query/pointmap.npy: missing"), "{error}");
    }

    #[test]
    fn refuses_query_pointmap_of_wrong_layout() {
        let (dir, folder) = written();
        put_npy(&folder.join("pointmap.npy"), &[2, 3], &[0f32; 6]);
        let error = refusal(dir.path(), None);
        assert!(
            error.contains("query/pointmap.npy: expected float32 (H, W, 3), found float32 (2, 3)"),
            "{error}"
        );
        put_npy(&folder.join("pointmap.npy"), &[0, 3, 3], &[0f32; 0]);
        let error = refusal(dir.path(), None);
        assert!(
            error.contains("query/pointmap.npy: query image must be at least 1x1 pixels"),
            "{error}"
        );
    }

    #[test]
    fn refuses_query_pixel_outside_the_query_image() {
        let (dir, folder) = written();
        put_npy(
            &folder.join("matches/000004.npy"),
            &[2, 4],
            &[0i32, 0, 0, 0, 3, 0, 0, 0],
        );
        let error = refusal(dir.path(), None);
        assert!(
            error.contains(
                "query/matches/000004.npy: row 1: query pixel (x_q, y_q) = (3, 0) is outside the 3x2 image"
            ),
            "{error}"
        );
    }

    #[test]
    fn refuses_map_pixel_outside_the_map_image() {
        let (dir, folder) = written();
        put_npy(&folder.join("matches/000007.npy"), &[1, 4], &[0i32, 0, 2, 4]);
        let error = refusal(dir.path(), Some(MAP_SIZE));
        assert!(
            error.contains(
                "query/matches/000007.npy: row 0: map pixel (x_r, y_r) = (2, 4) is outside the 5x4 image"
            ),
            "{error}"
        );
        assert!(
            load_query(dir.path(), None).is_ok(),
            "without a map size only the sign is checked"
        );
        put_npy(&folder.join("matches/000007.npy"), &[1, 4], &[0i32, 0, -2, 1]);
        let error = refusal(dir.path(), None);
        assert!(
            error.contains("row 0: map pixel (x_r, y_r) = (-2, 1) has a negative coordinate"),
            "{error}"
        );
    }

    #[test]
    fn refuses_reference_files_off_the_pattern() {
        let (dir, folder) = written();
        put_npy(&folder.join("matches/4.npy"), &[0, 4], &[0i32; 0]);
        let error = refusal(dir.path(), None);
        assert!(
            error.contains("query/matches/4.npy: file name does not follow the pattern RRRRRR.npy"),
            "{error}"
        );
        fs::remove_file(folder.join("matches/4.npy")).unwrap();
        put_npy(&folder.join("matches/000009.npy"), &[1, 2], &[0i32; 2]);
        let error = refusal(dir.path(), None);
        assert!(
            error.contains("query/matches/000009.npy: expected int32 (N, 4), found int32 (1, 2)"),
            "{error}"
        );
    }

    #[test]
    fn writer_refuses_invalid_queries() {
        let dir = tempfile::tempdir().unwrap();
        let mut duplicated = sample_query();
        duplicated.references.push(ReferenceMatches {
            frame: 4,
            matches: vec![],
        });
        let error = write_query(dir.path(), &duplicated).unwrap_err().to_string();
        assert!(
            error.contains("000004.npy: the query matches map frame 4 more than once"),
            "{error}"
        );
        let mut outside = sample_query();
        outside.references[0]
            .matches
            .push((Pixel::new(0, 2), Pixel::new(0, 0)));
        let error = write_query(dir.path(), &outside).unwrap_err().to_string();
        assert!(
            error.contains("row 1: query pixel (x_q, y_q) = (0, 2) is outside the 3x2 image"),
            "{error}"
        );
        assert!(!dir.path().join("query").exists());
        write_query(dir.path(), &sample_query()).unwrap();
        let error = write_query(dir.path(), &sample_query()).unwrap_err().to_string();
        assert!(
            error.contains("refusing to write into a folder that is not empty"),
            "{error}"
        );
    }
}
