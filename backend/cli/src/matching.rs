//! `mast3r-nav match`: MASt3R on two images, written as a two-frame teach bundle.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use mnav_core::{ImageSize, PairMatches, Pixel, Pointmap, TeachRun};
use mnav_matcher::{
    DescMap, Mast3r, MatchOptions, config_from_json, device_by_name, fast_reciprocal_nns,
    fast_reciprocal_nns_with, load_checkpoint, load_image,
};
use serde_json::json;

use crate::output::{Stages, print_json_line};

#[derive(Debug, Args)]
pub struct MatchArgs {
    /// The checkpoint: the released MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth or a
    /// .safetensors export of it.
    #[arg(long)]
    weights: PathBuf,
    /// Network sizes as JSON (flat, or the parity fixture's config.json form); default: read off
    /// the checkpoint.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Long side the images are resized to (the released model works at 512).
    #[arg(long, default_value_t = 512)]
    size: u32,
    /// Where the network runs: cpu; wgpu (a real GPU, an error without one); auto (wgpu on a real
    /// GPU if there is one, else the CPU, saying why); wgpu:software (a software adapter, tests);
    /// cuda / cuda:N in a build with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    device: mnav_gpu::mast3r::Mast3rDevice,
    /// Where the reciprocal nearest-neighbour search runs: auto (a real GPU through wgpu if there
    /// is one, else the CPU), gpu or cpu. Both give the same matches.
    #[arg(long, default_value = "cpu")]
    compute: mnav_gpu::ComputeBackend,
    /// Seed spacing of the reciprocal nearest-neighbour search.
    #[arg(long, default_value_t = 8)]
    subsample: usize,
    /// Drop matches closer than this to the image border (pixels; the MASt3R README uses 3).
    #[arg(long, default_value_t = 0)]
    border: usize,
    img1: PathBuf,
    img2: PathBuf,
    /// Output folder (a teach bundle: meta.json, pointmaps/, conf/, matches/, frames/, matches.png).
    #[arg(long)]
    out: PathBuf,
    /// Also write the network's outputs for model(IMG1, IMG2) under raw/ as .npy.
    #[arg(long)]
    dump_raw: bool,
    /// Print one JSON line with counts and timings as the last line.
    #[arg(long)]
    json: bool,
}

pub fn run(args: MatchArgs) -> Result<()> {
    let mut stages = Stages::default();
    let device = device_by_name(args.device.candle_name())?;
    let clock = Instant::now();
    let config = match &args.config {
        Some(path) => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            Some(config_from_json(&text).with_context(|| format!("{}", path.display()))?)
        }
        None => None,
    };
    let (config, weights) = load_checkpoint(&args.weights, config.as_ref(), &device)?;
    let model = match args.device.accelerate(&config, &weights)? {
        Some(gpu) => Network::Gpu(gpu),
        None => Network::Cpu(Box::new(Mast3r::from_weights(&config, &weights)?)),
    };
    drop(weights);
    stages.insert("load", clock.elapsed().as_secs_f64());
    let clock = Instant::now();
    let a = load_image(&args.img1, args.size, &device)?;
    let b = load_image(&args.img2, args.size, &device)?;
    stages.insert("preprocess", clock.elapsed().as_secs_f64());
    let clock = Instant::now();
    let pair = model.infer(&a.tensor, &b.tensor)?;
    stages.insert("network", clock.elapsed().as_secs_f64());
    if (a.width, a.height) != (b.width, b.height) {
        if args.dump_raw {
            dump_raw(&args.out, &pair)?;
        }
        bail!(
            "{} and {} preprocess to {}x{} and {}x{}: a teach bundle holds images of one size",
            args.img1.display(),
            args.img2.display(),
            a.width,
            a.height,
            b.width,
            b.height
        );
    }
    // Each image's pointmap in its own camera frame, from the self-pair (as MASt3R-Nav does).
    let clock = Instant::now();
    let own_a = model.infer(&a.tensor, &a.tensor)?.view1;
    let own_b = model.infer(&b.tensor, &b.tensor)?.view1;
    stages.insert("self_pairs", clock.elapsed().as_secs_f64());
    let clock = Instant::now();
    let options = MatchOptions {
        subsample: args.subsample,
        border: (args.border > 0).then_some(args.border),
        ..MatchOptions::default()
    };
    let d1 = DescMap::new(
        pair.view1.height,
        pair.view1.width,
        pair.view1.desc_dim,
        &pair.view1.desc,
    )?;
    let d2 = DescMap::new(
        pair.view2.height,
        pair.view2.width,
        pair.view2.desc_dim,
        &pair.view2.desc,
    )?;
    let compute = args.compute.resolve()?;
    tracing::info!("matching on {}", compute.description);
    let matches = match &compute.gpu {
        Some(gpu) => {
            let search = mnav_gpu::GpuDescriptorSearch { gpu };
            fast_reciprocal_nns_with(&d1, &d2, &options, &search)?
        }
        None => fast_reciprocal_nns(&d1, &d2, &options)?,
    };
    stages.insert("matching", clock.elapsed().as_secs_f64());
    let size = ImageSize::new(a.width, a.height);
    let pointmap = |pts: &[f32]| -> Result<Pointmap> {
        Ok(Pointmap::new(
            size,
            pts.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        )?)
    };
    let pixel = |xy: &[usize; 2]| Pixel::new(xy[0] as u32, xy[1] as u32);
    let pairs = vec![PairMatches {
        frame_a: 0,
        frame_b: 1,
        matches: matches
            .xy1
            .iter()
            .zip(&matches.xy2)
            .map(|(p, q)| (pixel(p), pixel(q)))
            .collect(),
    }];
    let run = TeachRun {
        pointmaps: vec![pointmap(&own_a.pts3d)?, pointmap(&own_b.pts3d)?],
        confidences: vec![own_a.conf.clone(), own_b.conf.clone()],
        pairs,
    };
    // The bundle first: its writer refuses a folder that already holds files.
    mnav_bundle::write_teach_bundle(&args.out, &run, None, None)?;
    if args.dump_raw {
        dump_raw(&args.out, &pair)?;
    }
    for (i, img) in [&a, &b].into_iter().enumerate() {
        mnav_bundle::write_frame_png(&args.out, i as u32, img.width, img.height, &img.rgb)?;
    }
    write_match_picture(
        &args.out.join("matches.png"),
        (&a.rgb, &b.rgb),
        a.width,
        a.height,
        &matches.xy1,
        &matches.xy2,
    )?;
    let report = json!({
        "matches": matches.xy1.len(),
        "width": a.width,
        "height": a.height,
        "device": model.describe(),
        "seconds": stages.into_map(),
    });
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "{} matches between {} and {} -> {}",
            matches.xy1.len(),
            args.img1.display(),
            args.img2.display(),
            args.out.display()
        );
        Ok(())
    }
}

/// The network where `--device` put it.
enum Network {
    Cpu(Box<Mast3r>),
    Gpu(std::sync::Arc<mnav_gpu::mast3r::GpuMast3r>),
}

impl Network {
    fn infer(&self, a: &candle_core::Tensor, b: &candle_core::Tensor) -> Result<mnav_matcher::PairOutput> {
        Ok(match self {
            Network::Cpu(m) => m.infer(a, b)?,
            Network::Gpu(g) => g.infer(a, b)?,
        })
    }

    fn describe(&self) -> String {
        match self {
            Network::Cpu(m) => mnav_matcher::Mast3rBackend::describe(m.as_ref()),
            Network::Gpu(g) => mnav_matcher::Mast3rBackend::describe(g.as_ref()),
        }
    }
}

/// The network's outputs for model(IMG1, IMG2) as `raw/view{1,2}_*.npy` (float32, channels last).
fn dump_raw(out: &Path, pair: &mnav_matcher::PairOutput) -> Result<()> {
    let raw = out.join("raw");
    std::fs::create_dir_all(&raw).with_context(|| format!("creating {}", raw.display()))?;
    for (view, output, pts) in [
        ("view1", &pair.view1, "pts3d"),
        ("view2", &pair.view2, "pts3d_in_other_view"),
    ] {
        let (h, w, d) = (output.height, output.width, output.desc_dim);
        let write = |name: &str, shape: &[usize], data: &[f32]| {
            mnav_bundle::write_npy_f32(&raw.join(format!("{view}_{name}.npy")), shape, data)
        };
        write(pts, &[h, w, 3], &output.pts3d)?;
        write("conf", &[h, w], &output.conf)?;
        write("desc", &[h, w, d], &output.desc)?;
        write("desc_conf", &[h, w], &output.desc_conf)?;
    }
    Ok(())
}

/// The two images side by side with a line per match.
fn write_match_picture(
    path: &Path,
    images: (&[u8], &[u8]),
    width: u32,
    height: u32,
    xy1: &[[usize; 2]],
    xy2: &[[usize; 2]],
) -> Result<()> {
    let (w, h) = (width as usize, height as usize);
    let mut canvas = vec![0u8; 2 * w * h * 3];
    for y in 0..h {
        for (k, img) in [images.0, images.1].into_iter().enumerate() {
            let src = &img[y * w * 3..(y + 1) * w * 3];
            let at = (y * 2 * w + k * w) * 3;
            canvas[at..at + w * 3].copy_from_slice(src);
        }
    }
    for (i, (p, q)) in xy1.iter().zip(xy2).enumerate() {
        // A colour per match, cycling through bright hues.
        let colour = [
            [255, 60, 60],
            [60, 220, 60],
            [70, 120, 255],
            [255, 210, 40],
            [230, 70, 230],
        ][i % 5];
        let (x0, y0) = (p[0] as f32, p[1] as f32);
        let (x1, y1) = ((q[0] + w) as f32, q[1] as f32);
        let steps = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
        for s in 0..=steps {
            let t = s as f32 / steps as f32;
            let (x, y) = ((x0 + (x1 - x0) * t) as usize, (y0 + (y1 - y0) * t) as usize);
            if x < 2 * w && y < h {
                let at = (y * 2 * w + x) * 3;
                canvas[at..at + 3].copy_from_slice(&colour);
            }
        }
    }
    image::save_buffer(path, &canvas, 2 * width, height, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("writing {}", path.display()))
}
