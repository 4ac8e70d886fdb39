use std::fs;
use std::path::PathBuf;

use mnav_core::Pixel;
use proptest::prelude::*;
use tempfile::TempDir;

use super::*;
use crate::test_support::{put_npy, raw_npy, same_run, sample_run};

const SIZE: ImageSize = ImageSize::new(4, 3);
const FRAMES: u32 = 3;

/// A valid 3-frame 4x3 bundle with confidences and a goal, to break one rule at a time.
struct Fixture {
    dir: TempDir,
    run: TeachRun,
    goal: Goal,
}

impl Fixture {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let run = sample_run(SIZE, FRAMES, true);
        let goal = Goal {
            frame: 2,
            pixels: vec![Pixel::new(1, 1), Pixel::new(3, 2)],
        };
        write_teach_bundle(dir.path(), &run, Some(&goal), None).unwrap();
        Self { dir, run, goal }
    }

    fn path(&self, relative: &str) -> PathBuf {
        self.dir.path().join(relative)
    }

    fn write(&self, relative: &str, bytes: &[u8]) {
        fs::write(self.path(relative), bytes).unwrap();
    }

    fn meta(&self, json: &str) {
        self.write("meta.json", json.as_bytes());
    }

    /// Loads the bundle, which must be refused with a message that starts with the full path of
    /// `file` and contains `rule`.
    fn assert_refused(&self, file: &str, rule: &str) {
        let error = load_teach_bundle(self.dir.path()).unwrap_err().to_string();
        let prefix = format!("{}: ", self.path(file).display());
        assert!(
            error.starts_with(&prefix),
            "message should start with {prefix:?}: {error}"
        );
        assert!(error.contains(rule), "message should contain {rule:?}: {error}");
    }
}

#[test]
fn loads_what_was_written() {
    let fixture = Fixture::new();
    let bundle = load_teach_bundle(fixture.dir.path()).unwrap();
    assert_eq!(bundle.meta, BundleMeta::new(SIZE, FRAMES, None));
    assert!(same_run(&bundle.run, &fixture.run));
    assert_eq!(bundle.goal, Some(fixture.goal));
    assert_eq!(bundle.intrinsics, None);
    let point = bundle.run.pointmaps[0].points()[0];
    assert!(point[0].is_nan(), "NaN points are legal and kept");
    assert_eq!(
        bundle.run.pointmaps[0].points()[11][2],
        -1.0,
        "z <= 0 points are legal and kept"
    );
}

#[test]
fn written_layout_matches_the_format() {
    let fixture = Fixture::new();
    let mut names: Vec<String> = walk(fixture.dir.path());
    names.sort();
    assert_eq!(
        names,
        [
            "conf/000000.npy",
            "conf/000001.npy",
            "conf/000002.npy",
            "goal.json",
            "matches/000000_000001.npy",
            "matches/000001_000002.npy",
            "meta.json",
            "pointmaps/000000.npy",
            "pointmaps/000001.npy",
            "pointmaps/000002.npy",
        ]
    );
    let meta = fs::read_to_string(fixture.path("meta.json")).unwrap();
    let value: serde_json::Value = serde_json::from_str(&meta).unwrap();
    assert_eq!(
        value,
        serde_json::json!({"version": 1, "width": 4, "height": 3, "frames": 3})
    );
    let goal = fs::read_to_string(fixture.path("goal.json")).unwrap();
    assert_eq!(goal, "{\"frame\":2,\"pixels\":[[1,1],[3,2]]}\n");
}

fn walk(root: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for entry in fs::read_dir(root).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            out.extend(walk(&path).into_iter().map(|inner| format!("{name}/{inner}")));
        } else {
            out.push(name);
        }
    }
    out
}

#[test]
fn intrinsics_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let intrinsics = Intrinsics {
        fx: 200.5,
        fy: 201.0,
        cx: 1.5,
        cy: 1.0,
    };
    write_teach_bundle(dir.path(), &sample_run(SIZE, 1, false), None, Some(intrinsics)).unwrap();
    let bundle = load_teach_bundle(dir.path()).unwrap();
    assert_eq!(bundle.intrinsics, Some(intrinsics));
    assert_eq!(bundle.meta.fx, Some(200.5));
    assert!(bundle.run.confidences.is_empty());
    assert!(bundle.run.pairs.is_empty());
    assert_eq!(bundle.goal, None);
}

#[test]
fn refuses_missing_meta() {
    let fixture = Fixture::new();
    fs::remove_file(fixture.path("meta.json")).unwrap();
    fixture.assert_refused("meta.json", "missing; every teach bundle starts with meta.json");
}

#[test]
fn refuses_meta_missing_field() {
    let fixture = Fixture::new();
    fixture.meta(r#"{"version": 1, "width": 4, "height": 3}"#);
    fixture.assert_refused("meta.json", "missing field `frames`");
}

#[test]
fn refuses_meta_of_other_version() {
    let fixture = Fixture::new();
    fixture.meta(r#"{"version": 2, "width": 4, "height": 3, "frames": 3, "new_field": true}"#);
    fixture.assert_refused(
        "meta.json",
        "version 2 is not supported (this build reads version 1)",
    );
    fixture.meta(r#"{"version": "1", "width": 4, "height": 3, "frames": 3}"#);
    fixture.assert_refused("meta.json", "version \"1\" is not supported");
}

#[test]
fn refuses_meta_syntax_and_types() {
    let fixture = Fixture::new();
    fixture.meta(r#"{"version": 1, "width": 4, "height": 3, "frames": 3"#);
    fixture.assert_refused("meta.json", "EOF");
    fixture.meta(r#"{"version": 1, "width": 4.5, "height": 3, "frames": 3}"#);
    fixture.assert_refused("meta.json", "expected u32");
    fixture.meta(r#"[1, 4, 3, 3]"#);
    fixture.assert_refused("meta.json", "must hold a JSON object {...}, found an array");
}

#[test]
fn refuses_meta_unknown_field() {
    let fixture = Fixture::new();
    fixture.meta(r#"{"version": 1, "width": 4, "height": 3, "frames": 3, "Fx": 100}"#);
    fixture.assert_refused("meta.json", "unknown field `Fx`");
}

#[test]
fn refuses_meta_zero_sizes() {
    let fixture = Fixture::new();
    fixture.meta(r#"{"version": 1, "width": 0, "height": 3, "frames": 3}"#);
    fixture.assert_refused("meta.json", "\"width\" must be at least 1, found 0");
    fixture.meta(r#"{"version": 1, "width": 4, "height": 3, "frames": 0}"#);
    fixture.assert_refused("meta.json", "\"frames\" must be at least 1, found 0");
}

#[test]
fn refuses_partial_or_invalid_intrinsics() {
    let fixture = Fixture::new();
    fixture.meta(r#"{"version": 1, "width": 4, "height": 3, "frames": 3, "fx": 100, "fy": 100}"#);
    fixture.assert_refused(
        "meta.json",
        "must be given together or not at all, found only fx, fy",
    );
    fixture
        .meta(r#"{"version": 1, "width": 4, "height": 3, "frames": 3, "fx": -1, "fy": 1, "cx": 1, "cy": 1}"#);
    fixture.assert_refused(
        "meta.json",
        "\"fx\" must be a positive finite focal length, found -1",
    );
    let meta =
        r#"{"version": 1, "width": 4, "height": 3, "frames": 3, "fx": 1, "fy": 1, "cx": 2, "cy": 1.5}"#;
    fixture.meta(meta);
    assert!(load_teach_bundle(fixture.dir.path()).is_ok());
}

#[test]
fn refuses_missing_pointmap() {
    let fixture = Fixture::new();
    fs::remove_file(fixture.path("pointmaps/000001.npy")).unwrap();
    fixture.assert_refused(
        "pointmaps/000001.npy",
        "missing; meta.json says frames = 3, so pointmaps/NNNNNN.npy must exist for every frame 0..=2",
    );
    fs::remove_dir_all(fixture.path("pointmaps")).unwrap();
    fixture.assert_refused("pointmaps/000000.npy", "missing");
}

#[test]
fn huge_frame_count_is_refused_without_allocating_for_it() {
    let fixture = Fixture::new();
    fixture.meta(r#"{"version": 1, "width": 4, "height": 3, "frames": 4000000000}"#);
    fixture.assert_refused(
        "pointmaps/000003.npy",
        "missing; meta.json says frames = 4000000000",
    );
}

#[test]
fn refuses_pointmap_of_wrong_dtype_or_shape() {
    let fixture = Fixture::new();
    put_npy(&fixture.path("pointmaps/000001.npy"), &[3, 4], &[0i32; 12]);
    fixture.assert_refused(
        "pointmaps/000001.npy",
        "expected float32 (3, 4, 3), found int32 (3, 4)",
    );
    put_npy(&fixture.path("pointmaps/000001.npy"), &[4, 3, 3], &[0f32; 36]);
    fixture.assert_refused(
        "pointmaps/000001.npy",
        "expected float32 (3, 4, 3), found float32 (4, 3, 3)",
    );
    fixture.write(
        "pointmaps/000001.npy",
        &raw_npy("<f8", false, "(3, 4, 3)", &[0; 288]),
    );
    fixture.assert_refused(
        "pointmaps/000001.npy",
        "expected float32 (3, 4, 3), found float64 (3, 4, 3)",
    );
    fixture.write(
        "pointmaps/000001.npy",
        &raw_npy(">f4", false, "(3, 4, 3)", &[0; 144]),
    );
    fixture.assert_refused(
        "pointmaps/000001.npy",
        "found big-endian float32 ('>f4') (3, 4, 3)",
    );
}

#[test]
fn refuses_fortran_order_pointmap() {
    let fixture = Fixture::new();
    fixture.write(
        "pointmaps/000002.npy",
        &raw_npy("<f4", true, "(3, 4, 3)", &[0; 144]),
    );
    fixture.assert_refused("pointmaps/000002.npy", "fortran_order is True");
}

#[test]
fn refuses_truncated_or_foreign_pointmap() {
    let fixture = Fixture::new();
    fixture.write(
        "pointmaps/000000.npy",
        &raw_npy("<f4", false, "(3, 4, 3)", &[0; 143]),
    );
    fixture.assert_refused(
        "pointmaps/000000.npy",
        "data is 143 bytes, but shape (3, 4, 3) of float32 needs exactly 144",
    );
    fixture.write("pointmaps/000000.npy", b"PNG\x89 not numpy at all");
    fixture.assert_refused("pointmaps/000000.npy", "not a .npy file");
}

#[test]
fn refuses_pointmap_past_the_last_frame() {
    let fixture = Fixture::new();
    put_npy(&fixture.path("pointmaps/000003.npy"), &[3, 4, 3], &[0f32; 36]);
    fixture.assert_refused(
        "pointmaps/000003.npy",
        "frame (3) must be below the frame count (meta.json: frames = 3)",
    );
}

#[test]
fn refuses_unknown_files_in_frame_folders() {
    let fixture = Fixture::new();
    fixture.write("pointmaps/notes.txt", b"hello");
    fixture.assert_refused(
        "pointmaps/notes.txt",
        "file name does not follow the pattern NNNNNN.npy",
    );
    fs::remove_file(fixture.path("pointmaps/notes.txt")).unwrap();
    fixture.write("conf/1.npy", b"");
    fixture.assert_refused("conf/1.npy", "does not follow the pattern NNNNNN.npy");
    fs::remove_file(fixture.path("conf/1.npy")).unwrap();
    fs::create_dir(fixture.path("conf/000005.npy")).unwrap();
    fixture.assert_refused("conf/000005.npy", "expected a file");
}

#[test]
fn refuses_partial_confidences() {
    let fixture = Fixture::new();
    fs::remove_file(fixture.path("conf/000001.npy")).unwrap();
    fs::remove_file(fixture.path("conf/000002.npy")).unwrap();
    fixture.assert_refused(
        "conf/000001.npy",
        "missing; confidences are optional, but conf/ must hold a file for every frame or for none (1 of 3 present)",
    );
}

#[test]
fn no_confidences_is_fine() {
    let fixture = Fixture::new();
    for frame in 0..FRAMES {
        fs::remove_file(fixture.path(&format!("conf/{}", frame_file_name(frame)))).unwrap();
    }
    assert!(
        load_teach_bundle(fixture.dir.path())
            .unwrap()
            .run
            .confidences
            .is_empty(),
        "empty conf/"
    );
    fs::remove_dir(fixture.path("conf")).unwrap();
    assert!(
        load_teach_bundle(fixture.dir.path())
            .unwrap()
            .run
            .confidences
            .is_empty(),
        "no conf/"
    );
}

#[test]
fn refuses_confidence_of_wrong_shape() {
    let fixture = Fixture::new();
    put_npy(&fixture.path("conf/000000.npy"), &[3, 4, 1], &[1f32; 12]);
    fixture.assert_refused(
        "conf/000000.npy",
        "expected float32 (3, 4), found float32 (3, 4, 1)",
    );
}

#[test]
fn refuses_match_file_name_off_the_pattern() {
    let fixture = Fixture::new();
    for name in ["000000-000002.npy", "0_2.npy", "000000_000002.npz", "README"] {
        let relative = format!("matches/{name}");
        put_npy(&fixture.path(&relative), &[0, 4], &[0i32; 0]);
        fixture.assert_refused(
            &relative,
            "file name does not follow the pattern AAAAAA_BBBBBB.npy",
        );
        fs::remove_file(fixture.path(&relative)).unwrap();
    }
}

#[test]
fn refuses_pair_not_in_order() {
    let fixture = Fixture::new();
    put_npy(&fixture.path("matches/000003_000002.npy"), &[0, 4], &[0i32; 0]);
    fixture.assert_refused(
        "matches/000003_000002.npy",
        "frame A (3) must be below frame B (2)",
    );
    fs::remove_file(fixture.path("matches/000003_000002.npy")).unwrap();
    put_npy(&fixture.path("matches/000001_000001.npy"), &[0, 4], &[0i32; 0]);
    fixture.assert_refused(
        "matches/000001_000001.npy",
        "frame A (1) must be below frame B (1)",
    );
}

#[test]
fn refuses_pair_past_the_last_frame() {
    let fixture = Fixture::new();
    put_npy(&fixture.path("matches/000001_000003.npy"), &[0, 4], &[0i32; 0]);
    fixture.assert_refused(
        "matches/000001_000003.npy",
        "frame B (3) must be below the frame count (meta.json: frames = 3)",
    );
}

#[test]
fn refuses_match_pixel_out_of_range() {
    let fixture = Fixture::new();
    let file = "matches/000000_000002.npy";
    put_npy(&fixture.path(file), &[2, 4], &[0i32, 0, 3, 2, 1, 1, 4, 0]);
    fixture.assert_refused(
        file,
        "row 1: pixel B (x_b, y_b) = (4, 0) is outside the 4x3 image",
    );
    put_npy(&fixture.path(file), &[1, 4], &[0i32, -1, 0, 0]);
    fixture.assert_refused(
        file,
        "row 0: pixel A (x_a, y_a) = (0, -1) is outside the 4x3 image",
    );
    put_npy(&fixture.path(file), &[1, 4], &[0i32, 3, 0, 0]);
    fixture.assert_refused(
        file,
        "row 0: pixel A (x_a, y_a) = (0, 3) is outside the 4x3 image",
    );
}

#[test]
fn refuses_match_file_of_wrong_dtype_or_shape() {
    let fixture = Fixture::new();
    let file = "matches/000000_000002.npy";
    put_npy(&fixture.path(file), &[2, 3], &[0i32; 6]);
    fixture.assert_refused(file, "expected int32 (N, 4), found int32 (2, 3)");
    fixture.write(file, &raw_npy("<i8", false, "(2, 4)", &[0; 64]));
    fixture.assert_refused(file, "expected int32 (N, 4), found int64 (2, 4)");
    put_npy(&fixture.path(file), &[8], &[0i32; 8]);
    fixture.assert_refused(file, "expected int32 (N, 4), found int32 (8,)");
    put_npy(&fixture.path(file), &[2, 4], &[0f32; 8]);
    fixture.assert_refused(file, "expected int32 (N, 4), found float32 (2, 4)");
}

#[test]
fn empty_match_file_and_missing_match_folder_are_fine() {
    let fixture = Fixture::new();
    put_npy(&fixture.path("matches/000000_000002.npy"), &[0, 4], &[0i32; 0]);
    let bundle = load_teach_bundle(fixture.dir.path()).unwrap();
    let keys: Vec<(u32, u32)> = bundle.run.pairs.iter().map(|p| (p.frame_a, p.frame_b)).collect();
    assert_eq!(keys, [(0, 1), (0, 2), (1, 2)], "pairs sorted by (A, B)");
    assert!(bundle.run.pairs[1].matches.is_empty());
    fs::remove_dir_all(fixture.path("matches")).unwrap();
    assert!(
        load_teach_bundle(fixture.dir.path())
            .unwrap()
            .run
            .pairs
            .is_empty()
    );
}

#[test]
fn refuses_goal_out_of_range() {
    let fixture = Fixture::new();
    fixture.write("goal.json", br#"{"frame": 3, "pixels": [[0, 0]]}"#);
    fixture.assert_refused(
        "goal.json",
        "goal frame (3) must be below the frame count (meta.json: frames = 3)",
    );
    fixture.write("goal.json", br#"{"frame": 0, "pixels": [[0, 0], [1, 3]]}"#);
    fixture.assert_refused("goal.json", "pixels[1] = (1, 3) is outside the 4x3 image");
    fixture.write("goal.json", br#"{"frame": 0, "pixels": []}"#);
    fixture.assert_refused("goal.json", "\"pixels\" must list at least one pixel");
    fixture.write("goal.json", br#"{"frame": 0}"#);
    fixture.assert_refused("goal.json", "missing field `pixels`");
}

#[test]
fn writer_refuses_a_folder_that_is_not_empty() {
    let fixture = Fixture::new();
    let error = write_teach_bundle(fixture.dir.path(), &fixture.run, None, None)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("refusing to write into a folder that is not empty"),
        "{error}"
    );
}

#[test]
fn writer_refuses_what_the_loader_would_refuse() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("bundle");
    let message = |run: &TeachRun, goal: Option<&Goal>, intrinsics| {
        write_teach_bundle(&target, run, goal, intrinsics)
            .unwrap_err()
            .to_string()
    };
    let run = sample_run(SIZE, FRAMES, false);

    let mut reversed = run.clone();
    reversed.pairs[0] = PairMatches {
        frame_a: 2,
        frame_b: 0,
        matches: Vec::new(),
    };
    assert!(
        message(&reversed, None, None).contains("000002_000000.npy: frame A (2) must be below frame B (0)")
    );

    let mut duplicated = run.clone();
    duplicated.pairs.push(duplicated.pairs[0].clone());
    assert!(
        message(&duplicated, None, None)
            .contains("000000_000001.npy: the run holds this pair more than once")
    );

    let goal = Goal {
        frame: 3,
        pixels: vec![Pixel::new(0, 0)],
    };
    assert!(message(&run, Some(&goal), None).contains("goal.json: goal frame (3) must be below"));

    let bad_intrinsics = Intrinsics {
        fx: f64::NAN,
        fy: 1.0,
        cx: 0.0,
        cy: 0.0,
    };
    assert!(
        message(&run, None, Some(bad_intrinsics)).contains("\"fx\" must be a positive finite focal length")
    );

    let mut mixed = run.clone();
    mixed.pointmaps[1] = Pointmap::invalid(ImageSize::new(2, 2));
    assert!(message(&mixed, None, None).contains("frame 1: pointmap size differs from frame 0"));

    assert!(message(&TeachRun::default(), None, None).contains("at least one frame"));
    assert!(!target.exists(), "nothing is written when the input is refused");
}

/// Small random runs: 1-3 frames of up to 5x4 pixels with arbitrary floats (NaN, infinities,
/// negative z included), optional confidences, a random subset of ordered pairs with random matches,
/// an optional goal and optional intrinsics.
fn arbitrary_bundle() -> impl Strategy<Value = (TeachRun, Option<Goal>, Option<Intrinsics>)> {
    (1u32..=5, 1u32..=4, 1u32..=3, any::<bool>()).prop_flat_map(
        |(width, height, frames, with_confidences)| {
            let size = ImageSize::new(width, height);
            let pixel_count = size.pixel_count();
            let pixel = move || (0..width, 0..height).prop_map(|(x, y)| Pixel::new(x, y));
            let pointmaps = prop::collection::vec(
                prop::collection::vec(prop::array::uniform3(any::<f32>()), pixel_count)
                    .prop_map(move |points| Pointmap::new(size, points).unwrap()),
                frames as usize,
            );
            let confidences = if with_confidences {
                prop::collection::vec(prop::collection::vec(any::<f32>(), pixel_count), frames as usize)
                    .boxed()
            } else {
                Just(Vec::new()).boxed()
            };
            let ordered_pairs: Vec<(u32, u32)> = (0..frames)
                .flat_map(|a| (a + 1..frames).map(move |b| (a, b)))
                .collect();
            let pairs = prop::sample::subsequence(ordered_pairs.clone(), 0..=ordered_pairs.len())
                .prop_flat_map(move |keys| {
                    keys.into_iter()
                        .map(|(frame_a, frame_b)| {
                            prop::collection::vec((pixel(), pixel()), 0..6).prop_map(move |matches| {
                                PairMatches {
                                    frame_a,
                                    frame_b,
                                    matches,
                                }
                            })
                        })
                        .collect::<Vec<_>>()
                });
            let goal = prop::option::of(
                (0..frames, prop::collection::vec(pixel(), 1..4))
                    .prop_map(|(frame, pixels)| Goal { frame, pixels }),
            );
            let intrinsics =
                prop::option::of((0.1f64..1000.0, 0.1f64..1000.0, -10.0f64..10.0, -10.0f64..10.0))
                    .prop_map(|k| k.map(|(fx, fy, cx, cy)| Intrinsics { fx, fy, cx, cy }));
            (pointmaps, confidences, pairs, goal, intrinsics).prop_map(
                |(pointmaps, confidences, pairs, goal, intrinsics)| {
                    (
                        TeachRun {
                            pointmaps,
                            confidences,
                            pairs,
                        },
                        goal,
                        intrinsics,
                    )
                },
            )
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn written_bundles_load_back_equal((run, goal, intrinsics) in arbitrary_bundle()) {
        let dir = tempfile::tempdir().unwrap();
        write_teach_bundle(dir.path(), &run, goal.as_ref(), intrinsics).unwrap();
        let bundle = load_teach_bundle(dir.path()).unwrap();
        prop_assert!(same_run(&bundle.run, &run));
        prop_assert_eq!(bundle.goal, goal);
        prop_assert_eq!(bundle.intrinsics, intrinsics);
        prop_assert_eq!(bundle.meta.frames as usize, run.frame_count());
    }
}
