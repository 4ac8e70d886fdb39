#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Parity of the image preprocessing against the `mast3r-tiny` fixtures (official `load_images`
//! at size 64, Pillow 13.0.0).
//!
//! Measured (this resampler, a reimplementation of Pillow's 22-bit fixed-point resampler):
//! `rgb_u8_resized` matches for all six raw views with max |diff| = 0 and 100% exact values;
//! `images_model_size/` gives `img` bit for bit.

use std::path::{Path, PathBuf};

use candle_core::Device;
use mnav_matcher::preprocess::{PreprocessError, load_image};
use safetensors::SafeTensors;

const VIEWS: [&str; 6] = [
    "pair1.view1",
    "pair1.view2",
    "pair2.view1",
    "pair2.view2",
    "pair3.view1",
    "pair3.view2",
];

fn fixtures() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/mast3r-tiny");
    if p.join("inputs.safetensors").exists() {
        Some(p)
    } else {
        eprintln!("skipping: fixtures not found at {}", p.display());
        None
    }
}

fn file_name(view: &str) -> String {
    format!("{}.png", view.replace('.', "_"))
}

/// `(shape, raw little-endian bytes)` of one tensor.
fn tensor(st: &SafeTensors<'_>, name: &str) -> (Vec<usize>, Vec<u8>) {
    let t = st.tensor(name).unwrap();
    (t.shape().to_vec(), t.data().to_vec())
}

#[test]
fn model_size_images_give_img_bit_for_bit() {
    let Some(dir) = fixtures() else { return };
    let bytes = std::fs::read(dir.join("inputs.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    for view in VIEWS {
        let path = dir.join("images_model_size").join(file_name(view));
        let img = load_image(&path, 64, &Device::Cpu).unwrap();

        let (shape, raw) = tensor(&st, &format!("{view}.img"));
        assert_eq!(img.tensor.dims(), shape.as_slice(), "{view}: shape");
        let want: Vec<u32> = raw
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let got: Vec<u32> = img
            .tensor
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        let differing = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(differing, 0, "{view}: {differing} values differ from img");

        let (_, ts) = tensor(&st, &format!("{view}.true_shape"));
        let ts: Vec<i32> = ts
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let (h, w) = img.true_shape();
        assert_eq!(ts, vec![h as i32, w as i32], "{view}: true_shape");
        // Already at model size: no resize, no crop.
        assert_eq!(img.resized_size, img.original_size, "{view}");
        assert_eq!(img.crop, (0, 0, w, h), "{view}");
    }
}

/// (view, raw WxH, resized WxH, crop box).
type Row = (&'static str, (u32, u32), (u32, u32), (u32, u32, u32, u32));

#[test]
fn raw_images_match_resized_rgb() {
    let Some(dir) = fixtures() else { return };
    let bytes = std::fs::read(dir.join("inputs.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    // (view, raw WxH, resized WxH, crop box) from README §2.
    let table: [Row; 6] = [
        ("pair1.view1", (100, 80), (64, 51), (0, 1, 64, 49)),
        ("pair1.view2", (70, 70), (64, 64), (0, 8, 64, 56)),
        ("pair2.view1", (80, 100), (51, 64), (1, 0, 49, 64)),
        ("pair2.view2", (30, 40), (48, 64), (0, 0, 48, 64)),
        ("pair3.view1", (40, 32), (64, 51), (0, 1, 64, 49)),
        ("pair3.view2", (50, 90), (36, 64), (2, 0, 34, 64)),
    ];
    let (mut total, mut exact, mut max_diff) = (0usize, 0usize, 0u8);
    for (view, raw, resized, crop) in table {
        let path = dir.join("images").join(file_name(view));
        let img = load_image(&path, 64, &Device::Cpu).unwrap();
        assert_eq!(img.original_size, raw, "{view}: raw size");
        assert_eq!(img.resized_size, resized, "{view}: resized size");
        assert_eq!(img.crop, crop, "{view}: crop box");

        let (shape, want) = tensor(&st, &format!("{view}.rgb_u8_resized"));
        assert_eq!(
            shape,
            vec![img.height as usize, img.width as usize, 3],
            "{view}: rgb shape"
        );
        assert_eq!(img.rgb.len(), want.len());
        let (mut v_exact, mut v_max) = (0usize, 0u8);
        for (&a, &b) in img.rgb.iter().zip(&want) {
            let d = a.abs_diff(b);
            v_max = v_max.max(d);
            v_exact += usize::from(d == 0);
        }
        eprintln!(
            "{view}: max |diff| = {v_max}, exact {v_exact}/{} ({:.3}%)",
            want.len(),
            100.0 * v_exact as f64 / want.len() as f64
        );
        let within1 = img
            .rgb
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.abs_diff(**b) <= 1)
            .count();
        assert!(
            within1 * 100 >= want.len() * 99,
            "{view}: only {within1}/{} values within ±1",
            want.len()
        );
        total += want.len();
        exact += v_exact;
        max_diff = max_diff.max(v_max);
    }
    eprintln!(
        "all views: max |diff| = {max_diff}, exact {exact}/{total} ({:.3}%)",
        100.0 * exact as f64 / total as f64
    );
}

fn message(err: &PreprocessError) -> String {
    err.to_string()
}

#[test]
fn missing_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no_such_image.png");
    let err = load_image(&path, 64, &Device::Cpu).unwrap_err();
    assert!(matches!(err, PreprocessError::Open { .. }), "{err:?}");
    let msg = message(&err);
    assert!(msg.contains("no_such_image.png"), "{msg}");
}

#[test]
fn non_image_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["notes.txt", "fake.png", "fake.jpg"] {
        let path: &Path = &dir.path().join(name);
        std::fs::write(path, b"this is not an image at all\n").unwrap();
        let err = load_image(path, 64, &Device::Cpu).unwrap_err();
        assert!(matches!(err, PreprocessError::Decode { .. }), "{name}: {err:?}");
        let msg = message(&err);
        assert!(msg.contains(name), "{msg}");
    }
}

#[test]
fn truncated_png_is_a_clear_error() {
    let Some(dir) = fixtures() else { return };
    let bytes = std::fs::read(dir.join("images/pair1_view1.png")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("truncated.png");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_image(&path, 64, &Device::Cpu).unwrap_err();
    assert!(matches!(err, PreprocessError::Decode { .. }), "{err:?}");
    assert!(message(&err).contains("truncated.png"));
}
