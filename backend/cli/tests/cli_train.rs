//! `mast3r-nav train data`, `train fit`, `sim episode --controller pixelreact` and `eval` end to
//! end on a tiny dataset: shards that decode, weights that load and drive, resumable training, the
//! evaluation table's JSON, and the seed split between training and evaluation enforced.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mast3r-nav"))
        .args(args)
        .output()
        .expect("run mast3r-nav")
}

fn ok(args: &[&str]) -> serde_json::Value {
    let out = run(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

#[test]
fn train_data_fit_episode_and_eval() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let d = data.to_str().unwrap();
    let report = ok(&[
        "train",
        "data",
        "--out",
        d,
        "--scenes",
        "1",
        "--first-seed",
        "3",
        "--states",
        "12",
        "--tasks",
        "imitate,reverse",
        "--json",
    ]);
    let samples = report["samples"].as_u64().unwrap();
    assert!(samples >= 8, "{report}");
    let shard = std::fs::read(data.join("scene-00003.mnds")).unwrap();
    let decoded = mnav_control::decode_shard(&shard).unwrap();
    assert_eq!(decoded.len() as u64, samples);
    assert!(
        decoded.iter().any(|s| s.waypixel.iter().any(|&g| g > 50)),
        "some view sees low costs"
    );
    // A rerun keeps the finished shard.
    let again = ok(&[
        "train",
        "data",
        "--out",
        d,
        "--scenes",
        "1",
        "--first-seed",
        "3",
        "--json",
    ]);
    assert_eq!(again["shards_kept"], 1);

    let fit = tmp.path().join("fit");
    let f = fit.to_str().unwrap();
    let base = [
        "train",
        "fit",
        "--data",
        d,
        "--out",
        f,
        "--batch",
        "4",
        "--validation",
        "0.2",
        "--json",
    ];
    let first = ok(&[&base[..], &["--epochs", "1"]].concat());
    assert_eq!(
        first["steps"].as_u64().unwrap(),
        (samples - (samples as f64 * 0.2) as u64) / 4
    );
    for name in [
        "weights.safetensors",
        "best.safetensors",
        "checkpoint.safetensors",
        "loss.csv",
        "loss.png",
    ] {
        assert!(fit.join(name).exists(), "{name}");
    }
    // Resuming trains only the missing epoch.
    let resumed = ok(&[&base[..], &["--epochs", "2", "--resume"]].concat());
    assert_eq!(
        resumed["steps"].as_u64().unwrap(),
        2 * first["steps"].as_u64().unwrap()
    );
    let csv = std::fs::read_to_string(fit.join("loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    // The shipped file is the best epoch's weights by validation loss.
    let losses: Vec<f32> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    let best_epoch = if losses[1] < losses[0] { 2 } else { 1 };
    assert_eq!(resumed["best_epoch"], best_epoch);
    assert_eq!(
        std::fs::read(fit.join("weights.safetensors")).unwrap(),
        std::fs::read(fit.join("best.safetensors")).unwrap()
    );

    let weights = fit.join("weights.safetensors");
    let w = weights.to_str().unwrap();
    let episode = tmp.path().join("ep");
    let summary = ok(&[
        "sim",
        "episode",
        "--scene",
        "procedural:10004",
        "--task",
        "imitate",
        "--controller",
        "pixelreact",
        "--weights",
        w,
        "--out",
        episode.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(summary["controller"], "pixelreact");
    assert!(summary["steps"].as_u64().unwrap() >= 1);

    // DAgger: states along the trained controller's own drives, labelled, and nothing else.
    let dagger = tmp.path().join("dagger");
    let report = ok(&[
        "train",
        "data",
        "--out",
        dagger.to_str().unwrap(),
        "--scenes",
        "1",
        "--first-seed",
        "3",
        "--tasks",
        "imitate",
        "--states",
        "0",
        "--path-states",
        "0",
        "--policy",
        w,
        "--policy-states",
        "6",
        "--json",
    ]);
    let driven = report["samples"].as_u64().unwrap();
    assert!((1..=6).contains(&driven), "{report}");
    let shard = std::fs::read(dagger.join("scene-00003.mnds")).unwrap();
    assert_eq!(mnav_control::decode_shard(&shard).unwrap().len() as u64, driven);
    // Whole drives, every costed step in order, for `train context`.
    let drives = tmp.path().join("drives");
    let dr = drives.to_str().unwrap();
    let drive_args = [
        "train",
        "data",
        "--out",
        dr,
        "--scenes",
        "1",
        "--first-seed",
        "3",
        "--tasks",
        "imitate",
        "--policy",
        w,
        "--drives",
        "--json",
    ];
    let report = ok(&drive_args);
    let steps = report["samples"].as_u64().unwrap();
    assert!(steps >= 1, "{report}");
    let shard = std::fs::read(drives.join("drive-00003-imitate.mnds")).unwrap();
    let drive = mnav_control::decode_shard(&shard).unwrap();
    assert_eq!(drive.len() as u64, steps);
    // The first step is the episode's start, about 5 m (geodesic) from the goal.
    assert!((drive[0].distance - 5.0).abs() < 0.5, "{}", drive[0].distance);
    let again = ok(&drive_args);
    assert_eq!(
        (again["samples"].as_u64(), again["shards_kept"].as_u64()),
        (Some(steps), Some(1))
    );

    let context = tmp.path().join("context");
    let c = context.to_str().unwrap();
    let context_args = [
        "train",
        "context",
        "--weights",
        w,
        "--drives",
        dr,
        "--data",
        d,
        "--states",
        "5",
        "--context",
        "3",
        "--validation",
        "0",
        "--out",
        c,
        "--json",
    ];
    let report = ok(&[&context_args[..], &["--epochs", "2"]].concat());
    assert_eq!(report["drive_steps"].as_u64(), Some(steps));
    assert_eq!(report["states"].as_u64(), Some(5));
    let tuned = std::fs::read(context.join("weights.safetensors")).unwrap();
    assert_eq!(mnav_control::weights_context(&tuned).unwrap(), 3);
    assert!(context.join("loss.png").exists());
    // The embeddings are kept and reused (still one cache file after a second run); one step per
    // drive and epoch: 1 drive + 5 states.
    let caches = || {
        std::fs::read_dir(&context)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with("embeddings-"))
            .count()
    };
    assert_eq!(caches(), 1);
    let capped = ok(&[&context_args[..], &["--epochs", "1", "--steps-per-drive", "1"]].concat());
    assert_eq!(caches(), 1);
    assert_eq!(capped["drive_steps"].as_u64(), Some(steps));
    assert_eq!(capped["training_rows"].as_u64(), Some(6));
    let summary = ok(&[
        "sim",
        "episode",
        "--scene",
        "procedural:10004",
        "--task",
        "imitate",
        "--controller",
        "pixelreact",
        "--weights",
        context.join("weights.safetensors").to_str().unwrap(),
        "--out",
        tmp.path().join("ep-context").to_str().unwrap(),
        "--json",
    ]);
    assert!(summary["steps"].as_u64().unwrap() >= 1);

    // `train average`: the fit's weights (no context) and the context-tuned ones (3) disagree on
    // the context, so the mean needs --context; the mean of a file with itself is that file.
    let tuned_path = context.join("weights.safetensors");
    let t = tuned_path.to_str().unwrap();
    let mean_path = tmp.path().join("mean.safetensors");
    let m = mean_path.to_str().unwrap();
    let refused = run(&["train", "average", "--out", m, w, t]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--context"));
    assert!(!mean_path.exists(), "nothing written when refused");
    let report = ok(&["train", "average", "--out", m, "--context", "3", w, t, "--json"]);
    assert_eq!(report["context"].as_u64(), Some(3));
    assert_eq!(
        mnav_control::weights_context(&std::fs::read(&mean_path).unwrap()).unwrap(),
        3
    );
    ok(&["train", "average", "--out", m, w, w, "--json"]);
    let fitted =
        candle_core::safetensors::load_buffer(&std::fs::read(&weights).unwrap(), &candle_core::Device::Cpu)
            .unwrap();
    let same =
        candle_core::safetensors::load_buffer(&std::fs::read(&mean_path).unwrap(), &candle_core::Device::Cpu)
            .unwrap();
    assert_eq!(fitted.len(), same.len());
    for (name, tensor) in &fitted {
        let a = tensor.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = same[name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a, b, "{name}");
    }
    let one = run(&["train", "average", "--out", m, w]);
    assert!(!one.status.success(), "one file is not a mean");

    let out = run(&[
        "train",
        "data",
        "--out",
        tmp.path().join("bad").to_str().unwrap(),
        "--scenes",
        "1",
        "--policy",
        tmp.path().join("missing.safetensors").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.safetensors"));

    let table = ok(&[
        "eval",
        "--scenes",
        "1",
        "--tasks",
        "imitate",
        "--methods",
        "pixelreact,analytic",
        "--pixelreact-weights",
        w,
        "--noise",
        "none",
        "--json",
    ]);
    for method in ["pixelreact", "analytic"] {
        let cell = &table["methods"][method]["imitate"];
        for key in ["success", "spl", "soft_spl", "spl_published"] {
            let v = cell[key].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&v), "{method} {key} = {v}");
        }
        // Imitate's goal is a place, not an object: no failure can have ended at a goal object.
        assert_eq!(cell["failed_at_goal_object"], 0, "{method}: {cell}");
    }
}

#[test]
fn the_seed_split_and_bad_input_are_enforced() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("data");
    let out = run(&[
        "train",
        "data",
        "--out",
        d.to_str().unwrap(),
        "--scenes",
        "2",
        "--first-seed",
        "9999",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("10000"));
    // Drives need a policy to drive.
    let out = run(&["train", "data", "--out", d.to_str().unwrap(), "--drives"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--policy"));
    let out = run(&["eval", "--seed", "5", "--methods", "analytic"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("held-out"));
    let out = run(&["eval", "--submap", "0", "--methods", "analytic"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--submap"));
    // Fitting on a folder without shards, or on a damaged shard, says so.
    std::fs::create_dir_all(&d).unwrap();
    let out = run(&[
        "train",
        "fit",
        "--data",
        d.to_str().unwrap(),
        "--out",
        tmp.path().join("f").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("no .mnds shards"));
    std::fs::write(d.join("scene-00000.mnds"), b"MNAVDS01 broken").unwrap();
    let out = run(&[
        "train",
        "fit",
        "--data",
        d.to_str().unwrap(),
        "--out",
        tmp.path().join("f").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("scene-00000.mnds"));
    let out = run(&[
        "sim",
        "episode",
        "--scene",
        "procedural:1",
        "--task",
        "imitate",
        "--controller",
        "pixelreact",
        "--weights",
        d.join("missing.safetensors").to_str().unwrap(),
        "--out",
        tmp.path().join("e").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.safetensors"));
}

/// `train data --matcher rgbd` costs its states with the RGB-D matcher on the rendered frames, and
/// `train fit --init` fine-tunes from given weights: from the shipped PixelReact its first epoch
/// on those samples ends far below a network trained from scratch for the same steps.
#[test]
fn rgbd_training_data_and_fine_tuning_from_the_shipped_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let d = data.to_str().unwrap();
    let report = ok(&[
        "train",
        "data",
        "--out",
        d,
        "--scenes",
        "1",
        "--first-seed",
        "5",
        "--size",
        "small",
        "--states",
        "16",
        "--path-states",
        "8",
        "--tasks",
        "imitate",
        "--matcher",
        "rgbd",
        "--json",
    ]);
    assert_eq!(report["matcher"], "rgbd");
    let samples = report["samples"].as_u64().unwrap();
    assert!(samples >= 12, "{report}");
    let decoded = mnav_control::decode_shard(&std::fs::read(data.join("scene-00005.mnds")).unwrap()).unwrap();
    assert!(
        decoded
            .iter()
            .filter(|s| s.waypixel.iter().any(|&g| g > 50))
            .count()
            * 2
            >= decoded.len(),
        "most states are localised and see costs"
    );
    let weights = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../weights/pixelreact-small.safetensors"
    );
    let fit = |out: &str, init: Option<&str>| {
        let out = tmp.path().join(out);
        let mut args = vec![
            "train",
            "fit",
            "--data",
            d,
            "--out",
            out.to_str().unwrap(),
            "--batch",
            "4",
            "--validation",
            "0.25",
            "--epochs",
            "1",
            "--json",
        ];
        if let Some(w) = init {
            args.extend(["--init", w]);
        }
        ok(&args)["validation_loss"].as_f64().unwrap()
    };
    let (scratch, tuned) = (fit("scratch", None), fit("tuned", Some(weights)));
    assert!(
        tuned < 0.5 * scratch,
        "fine-tuned {tuned}, from scratch {scratch}"
    );
}
