//! `goal.json`: `{"frame": t, "pixels": [[x, y], ...]}`, the goal object's pixels in frame `t`.

use std::path::Path;

use mnav_core::{Goal, ImageSize, Pixel};
use serde::{Deserialize, Serialize};

use crate::BundleError;
use crate::atomic::{read_file, write_atomically};
use crate::layout::json_object;

/// The file as stored.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GoalFile {
    frame: u32,
    pixels: Vec<Vec<u32>>,
}

/// Reads a goal file on its own. Checks its syntax and that it lists at least one pixel; the frame
/// and pixel ranges depend on the bundle and are checked by [`crate::load_teach_bundle`] (or with
/// [`check_goal`]).
pub fn load_goal(path: &Path) -> Result<Goal, BundleError> {
    let bytes = read_file(path)?;
    parse_goal(path, &bytes)
}

pub(crate) fn parse_goal(path: &Path, bytes: &[u8]) -> Result<Goal, BundleError> {
    json_object(path, bytes)?;
    let file: GoalFile = serde_json::from_slice(bytes).map_err(|source| BundleError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    let invalid = |rule: String| BundleError::InvalidValue {
        path: path.to_path_buf(),
        rule,
    };
    if file.pixels.is_empty() {
        return Err(invalid("\"pixels\" must list at least one pixel".into()));
    }
    let mut pixels = Vec::with_capacity(file.pixels.len());
    for (index, pixel) in file.pixels.iter().enumerate() {
        let &[x, y] = pixel.as_slice() else {
            return Err(invalid(format!(
                "pixels[{index}] must be [x, y], found {} numbers",
                pixel.len()
            )));
        };
        pixels.push(Pixel::new(x, y));
    }
    Ok(Goal {
        frame: file.frame,
        pixels,
    })
}

/// Checks a goal against a bundle of `frames` frames of `size` images: frame in range, at least one
/// pixel, every pixel inside the image. `path` is the file the goal came from (or goes to).
pub fn check_goal(path: &Path, goal: &Goal, frames: u32, size: ImageSize) -> Result<(), BundleError> {
    if goal.frame >= frames {
        return Err(BundleError::FrameOutOfRange {
            path: path.to_path_buf(),
            what: "goal frame",
            frame: goal.frame,
            frames,
        });
    }
    if goal.pixels.is_empty() {
        return Err(BundleError::InvalidValue {
            path: path.to_path_buf(),
            rule: "\"pixels\" must list at least one pixel".into(),
        });
    }
    if let Some((index, pixel)) = goal.pixels.iter().enumerate().find(|(_, p)| !size.contains(**p)) {
        return Err(BundleError::PixelOutOfImage {
            path: path.to_path_buf(),
            location: format!("pixels[{index}]"),
            x: pixel.x.into(),
            y: pixel.y.into(),
            width: size.width,
            height: size.height,
        });
    }
    Ok(())
}

/// Writes a goal file atomically (no range checks: see [`check_goal`]).
pub fn write_goal(path: &Path, goal: &Goal) -> Result<(), BundleError> {
    let file = GoalFile {
        frame: goal.frame,
        pixels: goal.pixels.iter().map(|p| vec![p.x, p.y]).collect(),
    };
    let mut bytes = serde_json::to_vec(&file).map_err(|source| BundleError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    bytes.push(b'\n');
    write_atomically(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Goal, String> {
        parse_goal(Path::new("bundle/goal.json"), text.as_bytes()).map_err(|e| e.to_string())
    }

    #[test]
    fn parses_goal() {
        assert_eq!(
            parse(r#"{"frame": 4, "pixels": [[1, 2], [3, 4]]}"#),
            Ok(Goal {
                frame: 4,
                pixels: vec![Pixel::new(1, 2), Pixel::new(3, 4)]
            })
        );
    }

    #[test]
    fn refuses_malformed_goals() {
        let cases = [
            (r#"{"frame": 4, "pixels": []}"#, "at least one pixel"),
            (r#"{"pixels": [[1, 2]]}"#, "missing field `frame`"),
            (r#"{"frame": 4}"#, "missing field `pixels`"),
            (
                r#"{"frame": 4, "pixels": [[1, 2], [1, 2, 3]]}"#,
                "pixels[1] must be [x, y], found 3 numbers",
            ),
            (
                r#"[4, [[1, 2]]]"#,
                "must hold a JSON object {...}, found an array",
            ),
            (r#"{"frame": 4, "pixels": [[-1, 2]]}"#, "-1"),
            (r#"{"frame": -1, "pixels": [[1, 2]]}"#, "-1"),
            (
                r#"{"frame": 4, "pixels": [[1, 2]], "label": "door"}"#,
                "unknown field `label`",
            ),
            (r#"{"frame": 4, "pixels": [[1, 2]]"#, "EOF"),
        ];
        for (text, rule) in cases {
            let error = parse(text).unwrap_err();
            assert!(
                error.starts_with("bundle/goal.json: ") && error.contains(rule),
                "{text}: {error}"
            );
        }
    }

    #[test]
    fn checks_goal_against_bundle() {
        let path = Path::new("b/goal.json");
        let size = ImageSize::new(4, 3);
        let goal = |frame, x, y| Goal {
            frame,
            pixels: vec![Pixel::new(0, 0), Pixel::new(x, y)],
        };
        assert!(check_goal(path, &goal(1, 3, 2), 2, size).is_ok());
        let error = check_goal(path, &goal(2, 0, 0), 2, size).unwrap_err().to_string();
        assert_eq!(
            error,
            "b/goal.json: goal frame (2) must be below the frame count (meta.json: frames = 2)"
        );
        let error = check_goal(path, &goal(0, 4, 0), 2, size).unwrap_err().to_string();
        assert_eq!(error, "b/goal.json: pixels[1] = (4, 0) is outside the 4x3 image");
        let error = check_goal(path, &goal(0, 0, 3), 2, size).unwrap_err().to_string();
        assert!(error.contains("(0, 3) is outside"), "{error}");
        let empty = Goal {
            frame: 0,
            pixels: vec![],
        };
        assert!(
            check_goal(path, &empty, 2, size)
                .unwrap_err()
                .to_string()
                .contains("at least one pixel")
        );
    }
}
