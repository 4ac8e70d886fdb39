//! Files written by numpy itself (see `tests/data/README.md`): we read what numpy writes, refuse what we
//! must, and write the same bytes as `np.save`.

use std::fs;
use std::path::{Path, PathBuf};

use mnav_bundle::npy::{NpyArray, NpyElement, NpyVersion, decode_npy, encode_npy, parse_header, read_npy};
use mnav_bundle::{load_teach_bundle, write_teach_bundle};
use mnav_core::{Goal, ImageSize, Pixel};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

fn fixture_bytes(name: &str) -> Vec<u8> {
    let path = fixture(name);
    fs::read(&path).unwrap_or_else(|error| panic!("{}: {error}", path.display()))
}

/// Reads a fixture, checks its decoded contents, and checks that our writer reproduces its bytes.
fn assert_reads_and_rewrites<T: NpyElement + std::fmt::Debug + PartialEq>(
    name: &str,
    shape: &[usize],
    data: &[T],
) {
    let array: NpyArray<T> =
        read_npy(&fixture(name)).unwrap_or_else(|error| panic!("{name} should load: {error}"));
    assert_eq!(array.shape, shape, "{name}");
    assert_eq!(array.data, data, "{name}");
    let ours = encode_npy(shape, data).unwrap_or_else(|error| panic!("{name}: {error}"));
    assert!(
        ours == fixture_bytes(name),
        "{name}: our bytes differ from numpy's"
    );
}

#[test]
fn reads_and_rewrites_float32_like_np_save() {
    let values = [1.0f32, -2.5, 0.0, f32::INFINITY, 3.25, -0.0];
    let array = read_npy::<f32>(&fixture("f32_2x3.npy")).unwrap();
    assert_eq!(array.shape, [2, 3]);
    assert_eq!(
        array.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        values.map(f32::to_bits)
    );
    assert_eq!(
        encode_npy(&[2, 3], &values).unwrap(),
        fixture_bytes("f32_2x3.npy")
    );
    assert_reads_and_rewrites("f32_scalar.npy", &[], &[3.5f32]);
    assert_reads_and_rewrites::<f32>("f32_0x320x3.npy", &[0, 320, 3], &[]);
}

#[test]
fn reads_and_rewrites_int32_and_uint8_like_np_save() {
    assert_reads_and_rewrites(
        "i32_3x4.npy",
        &[3, 4],
        &[0i32, 1, 2, 3, 4, 5, 6, 7, -1, i32::MAX, i32::MIN, 9],
    );
    assert_reads_and_rewrites::<i32>("i32_0x4.npy", &[0, 4], &[]);
    assert_reads_and_rewrites("u8_5.npy", &[5], &[0u8, 1, 127, 128, 255]);
}

#[test]
fn reads_versions_2_and_3() {
    let expected: Vec<f32> = (0..12).map(|i| i as f32 / 4.0).collect();
    for (name, version) in [
        ("f32_2x2x3_v2.npy", NpyVersion::V2_0),
        ("f32_2x2x3_v3.npy", NpyVersion::V3_0),
    ] {
        let bytes = fixture_bytes(name);
        assert_eq!(parse_header(&bytes).unwrap().version, version, "{name}");
        assert_eq!(
            decode_npy::<f32>(&bytes).unwrap(),
            NpyArray {
                shape: vec![2, 2, 3],
                data: expected.clone()
            }
        );
    }
}

#[test]
fn refuses_what_numpy_writes_for_other_layouts() {
    let refusal = |name: &str| read_npy::<f32>(&fixture(name)).unwrap_err().to_string();
    let error = refusal("f32_big_endian.npy");
    assert!(
        error.contains("f32_big_endian.npy: dtype big-endian float32 ('>f4') is not supported"),
        "{error}"
    );
    let error = refusal("f32_fortran.npy");
    assert!(
        error.contains("f32_fortran.npy: fortran_order is True"),
        "{error}"
    );
    let error = read_npy::<i32>(&fixture("i64_2x4.npy")).unwrap_err().to_string();
    assert!(
        error.contains("dtype int64 ('<i8') is not supported; expected int32 ('<i4')"),
        "{error}"
    );
}

#[test]
fn loads_a_bundle_written_with_numpy_and_writes_the_same_arrays() {
    let bundle = load_teach_bundle(&fixture("tiny_bundle")).unwrap();
    assert_eq!(bundle.meta.image_size(), ImageSize::new(3, 2));
    assert_eq!(bundle.run.frame_count(), 2);
    let intrinsics = bundle.intrinsics.unwrap();
    assert_eq!(
        (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy),
        (2.5, 2.5, 1.5, 1.0)
    );
    let frame_1 = &bundle.run.pointmaps[1];
    assert!(frame_1.points()[0][0].is_nan());
    assert_eq!(
        frame_1.points()[5],
        [2.0, 1.0, 2.0],
        "pixel (x 2, y 1) of frame 1, row-major"
    );
    assert_eq!(bundle.run.confidences[1], vec![2.5; 6]);
    assert_eq!(bundle.run.pairs.len(), 1);
    assert_eq!(
        bundle.run.pairs[0].matches,
        [
            (Pixel::new(0, 0), Pixel::new(1, 0)),
            (Pixel::new(2, 1), Pixel::new(2, 1))
        ]
    );
    assert_eq!(
        bundle.goal,
        Some(Goal {
            frame: 1,
            pixels: vec![Pixel::new(2, 1), Pixel::new(1, 1)]
        })
    );

    let out = tempfile::tempdir().unwrap();
    write_teach_bundle(out.path(), &bundle.run, bundle.goal.as_ref(), bundle.intrinsics).unwrap();
    for file in [
        "pointmaps/000000.npy",
        "pointmaps/000001.npy",
        "conf/000000.npy",
        "conf/000001.npy",
        "matches/000000_000001.npy",
    ] {
        let ours = fs::read(out.path().join(file)).unwrap();
        assert!(
            ours == fixture_bytes(&format!("tiny_bundle/{file}")),
            "{file}: our bytes differ from numpy's"
        );
    }
    let reloaded = load_teach_bundle(out.path()).unwrap();
    assert_eq!(reloaded.meta, bundle.meta);
    assert_eq!(reloaded.goal, bundle.goal);
}
