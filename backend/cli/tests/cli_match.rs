//! `mast3r-nav match` on the parity fixtures: raw outputs equal the official ones, the bundle loads,
//! and the matches agree with the official matching of the official descriptors.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashSet;
use std::path::PathBuf;
use std::process::Command;

use candle_core::Device;

fn fixtures() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/mast3r-tiny");
    dir.exists().then_some(dir).or_else(|| {
        eprintln!("skipped: the MASt3R fixtures are not beside the repository");
        None
    })
}

#[test]
fn match_writes_a_bundle_raw_outputs_and_the_official_matches() {
    let Some(dir) = fixtures() else { return };
    // The network on the CPU, and on wgpu's software adapter (the GPU kernels).
    for device in ["cpu", "wgpu:software"] {
        match_on(&dir, device);
    }
}

fn match_on(dir: &std::path::Path, device: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pair1");
    let img = |v: u32| dir.join(format!("images_model_size/pair1_view{v}.png"));
    let result = Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .arg("match")
        .arg("--weights")
        .arg(dir.join("model.safetensors"))
        .arg("--config")
        .arg(dir.join("config.json"))
        // auto: a real GPU does the search if there is one (the same matches), else the CPU.
        .args([
            "--size",
            "64",
            "--dump-raw",
            "--json",
            "--compute",
            "auto",
            "--device",
            device,
            "--out",
        ])
        .arg(&out)
        .arg(img(1))
        .arg(img(2))
        .output()
        .unwrap();
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );
    let stdout = String::from_utf8(result.stdout).unwrap();
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();

    let expected = candle_core::safetensors::load_buffer(
        &std::fs::read(dir.join("outputs_pair1.safetensors")).unwrap(),
        &Device::Cpu,
    )
    .unwrap();
    for (file, key, tolerance) in [
        ("view1_pts3d", "fwd12.view1.pts3d", 1e-4f32),
        ("view1_conf", "fwd12.view1.conf", 5e-5),
        ("view1_desc", "fwd12.view1.desc", 5e-5),
        ("view1_desc_conf", "fwd12.view1.desc_conf", 5e-5),
        (
            "view2_pts3d_in_other_view",
            "fwd12.view2.pts3d_in_other_view",
            1e-4,
        ),
        ("view2_conf", "fwd12.view2.conf", 5e-5),
        ("view2_desc", "fwd12.view2.desc", 5e-5),
        ("view2_desc_conf", "fwd12.view2.desc_conf", 5e-5),
    ] {
        let ours = mnav_bundle::npy::read_npy::<f32>(&out.join(format!("raw/{file}.npy"))).unwrap();
        let theirs = &expected[key];
        assert_eq!(
            ours.shape,
            theirs.dims()[1..].to_vec(),
            "{file}: channels last, no batch axis"
        );
        let theirs = theirs.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let error = ours
            .data
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(error <= tolerance, "{file}: max-abs {error:e}");
    }

    let bundle = mnav_bundle::load_teach_bundle(&out).unwrap();
    assert_eq!(
        (bundle.meta.frames, bundle.meta.width, bundle.meta.height),
        (2, 64, 48)
    );
    assert!(out.join("frames/000001.png").exists() && out.join("matches.png").exists());
    let ours: HashSet<(u32, u32, u32, u32)> = bundle.run.pairs[0]
        .matches
        .iter()
        .map(|(a, b)| (a.x, a.y, b.x, b.y))
        .collect();
    let official = candle_core::safetensors::load_buffer(
        &std::fs::read(dir.join("matches.safetensors")).unwrap(),
        &Device::Cpu,
    )
    .unwrap();
    let rows = |key: &str| -> Vec<Vec<i64>> { official[key].to_vec2::<i64>().unwrap() };
    let (xy1, xy2) = (
        rows("pair1.readme_dot_s8.xy_view1"),
        rows("pair1.readme_dot_s8.xy_view2"),
    );
    let theirs: HashSet<(u32, u32, u32, u32)> = xy1
        .iter()
        .zip(&xy2)
        .map(|(a, b)| (a[0] as u32, a[1] as u32, b[0] as u32, b[1] as u32))
        .collect();
    let common = ours.intersection(&theirs).count();
    assert!(
        common as f64 >= 0.99 * theirs.len() as f64,
        "{common} of {} official matches",
        theirs.len()
    );
    assert_eq!(report["matches"].as_u64().unwrap() as usize, ours.len());
    let ran_on = report["device"].as_str().unwrap();
    assert_eq!(ran_on.starts_with("wgpu"), device.starts_with("wgpu"), "{ran_on}");
}

#[test]
fn a_missing_checkpoint_says_where_the_official_one_is() {
    let tmp = tempfile::tempdir().unwrap();
    let result = Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .args([
            "match",
            "--weights",
            "/nonexistent/weights.pth",
            "a.png",
            "b.png",
            "--out",
        ])
        .arg(tmp.path().join("x"))
        .output()
        .unwrap();
    assert!(!result.status.success());
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(
        err.contains("MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric"),
        "{err}"
    );
}

#[test]
fn a_cuda_device_without_the_cuda_build_says_how_to_get_one() {
    if cfg!(feature = "cuda") {
        return;
    }
    let Some(dir) = fixtures() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let img = dir.join("images_model_size/pair1_view1.png");
    let result = Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .arg("match")
        .arg("--weights")
        .arg(dir.join("model.safetensors"))
        .args(["--device", "cuda"])
        .arg(&img)
        .arg(&img)
        .arg("--out")
        .arg(tmp.path().join("x"))
        .output()
        .unwrap();
    assert!(!result.status.success());
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(err.contains("--features cuda"), "{err}");
    assert!(!tmp.path().join("x").exists(), "nothing written on a bad device");
}
