//! `mast3r-nav bench gpu`: each GPU kernel beside the CPU code it replaces, on the adapter asked
//! for, with the largest difference between the two answers (for the render stage: the largest
//! depth difference in metres, +inf if any instance id differs).

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use mnav_core::costmap::{CostSources, dense_costmap, min_plus_distance_at};
use mnav_core::rng::SplitMix64;
use mnav_core::synthetic::{SceneSpec, loop_pose, render_pointmap};
use mnav_core::{ImageSize, Pixel};
use mnav_gpu::{AdapterChoice, GpuCompute, GpuDescriptorSearch};
use mnav_matcher::matching::{
    DescMap, MatchOptions, fast_reciprocal_nns, fast_reciprocal_nns_with, synthetic_descriptors,
};
use mnav_sim::render::{CameraSpec, Frame, Renderer};
use serde_json::{Value, json};

use crate::output::print_json_line;

#[derive(Debug, Args)]
pub struct BenchGpuArgs {
    /// Adapter: auto (a real GPU; fails without one) or software (Mesa's lavapipe / llvmpipe).
    #[arg(long, default_value = "auto")]
    adapter: AdapterChoice,
    /// Image width and height of the costmap stages.
    #[arg(long, default_value_t = 512)]
    width: u32,
    #[arg(long, default_value_t = 384)]
    height: u32,
    /// Matched pixels (sources) of the dense costmap.
    #[arg(long, default_value_t = 5000)]
    sources: usize,
    /// Pixels costed by the bridging stage.
    #[arg(long, default_value_t = 2000)]
    bridging_pixels: usize,
    /// Descriptor-map width and height of the reciprocal-NN stage (smaller sizes keep a software
    /// adapter's run short).
    #[arg(long, default_value_t = 512)]
    nn_width: usize,
    #[arg(long, default_value_t = 384)]
    nn_height: usize,
    /// Procedural house whose camera view the render stage draws (320x240, the simulator's camera).
    #[arg(long, default_value = "procedural:3:medium")]
    render_scene: String,
    /// Timed runs per stage and backend after one untimed warm-up (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// Median seconds of `repeats` runs after a warm-up, and the last answer.
fn timed<T>(repeats: usize, mut f: impl FnMut() -> Result<T>) -> Result<(f64, T)> {
    let mut out = f()?;
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let clock = Instant::now();
        out = f()?;
        times.push(clock.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], out))
}

/// Largest |gpu − cpu| over the entries finite on both sides; `inf` if they disagree on which are
/// finite.
fn max_abs_diff(gpu: &[f32], cpu: &[f32]) -> f64 {
    gpu.iter()
        .zip(cpu)
        .fold(0.0, |m, (g, c)| match (g.is_finite(), c.is_finite()) {
            (true, true) => m.max(f64::from((g - c).abs())),
            (false, false) => m,
            _ => f64::INFINITY,
        })
}

pub fn gpu(args: BenchGpuArgs) -> Result<()> {
    if cfg!(debug_assertions) {
        tracing::warn!("debug build: timings are not representative; use --release");
    }
    let gpu = GpuCompute::new(args.adapter).context("opening the GPU adapter")?;
    let adapter = gpu.adapter().clone();
    let mut rng = SplitMix64::new(7);
    // A rendered pointmap of the synthetic teach loop, and sources on its valid points.
    let spec = SceneSpec {
        size: ImageSize::new(args.width, args.height),
        ..SceneSpec::paper_scale(1)
    };
    let pointmap = render_pointmap(&spec, &loop_pose(1.0));
    let valid: Vec<[f32; 3]> = pointmap
        .points()
        .iter()
        .copied()
        .filter(mnav_core::geometry::is_valid_point)
        .collect();
    anyhow::ensure!(!valid.is_empty(), "the synthetic view has no valid points");
    let points: Vec<[f32; 3]> = (0..args.sources).map(|_| valid[rng.below(valid.len())]).collect();
    let costs: Vec<f32> = (0..args.sources).map(|_| 30.0 * rng.unit()).collect();
    let sources = CostSources::new(&points, &costs);
    let pixels: Vec<Pixel> = (0..args.bridging_pixels)
        .map(|_| Pixel {
            x: rng.below(args.width as usize) as u32,
            y: rng.below(args.height as usize) as u32,
        })
        .collect();
    let mut stages = serde_json::Map::new();
    let mut stage = |name: &str, cpu_seconds: f64, gpu_seconds: f64, diff: f64| {
        stages.insert(
            name.to_string(),
            json!({"cpu_seconds": cpu_seconds, "gpu_seconds": gpu_seconds, "max_abs_diff": diff}),
        );
    };

    let (cpu_s, cpu) = timed(args.repeats, || Ok(dense_costmap(&pointmap, &sources)))?;
    let (gpu_s, on_gpu) = timed(args.repeats, || Ok(gpu.dense_costmap(&pointmap, &sources)?))?;
    stage(
        "dense_costmap",
        cpu_s,
        gpu_s,
        max_abs_diff(&on_gpu.costs, &cpu.costs),
    );

    let (cpu_s, cpu) = timed(args.repeats, || {
        Ok(min_plus_distance_at(&pointmap, &pixels, &sources))
    })?;
    let (gpu_s, on_gpu) = timed(args.repeats, || {
        Ok(gpu.min_plus_distance_at(&pointmap, &pixels, &sources)?)
    })?;
    stage("bridging_costs", cpu_s, gpu_s, max_abs_diff(&on_gpu, &cpu));

    let (h, w, d) = (args.nn_height, args.nn_width, 24);
    let a = synthetic_descriptors(h, w, d, 0.0, 0x9e37_79b9_7f4a_7c15);
    let b = synthetic_descriptors(h, w, d, 5.0, 0x2545_f491_4f6c_dd1d);
    let (m1, m2) = (DescMap::new(h, w, d, &a)?, DescMap::new(h, w, d, &b)?);
    let options = MatchOptions::default();
    let search = GpuDescriptorSearch { gpu: &gpu };
    let (cpu_s, cpu) = timed(args.repeats, || Ok(fast_reciprocal_nns(&m1, &m2, &options)?))?;
    let (gpu_s, on_gpu) = timed(args.repeats, || {
        Ok(fast_reciprocal_nns_with(&m1, &m2, &options, &search)?)
    })?;
    // Matches as pixel pairs: 0 when identical, else the number of pairs only one side found.
    let pairs = |m: &mnav_matcher::Matches| -> std::collections::BTreeSet<(usize, usize)> {
        m.idx1.iter().copied().zip(m.idx2.iter().copied()).collect()
    };
    let differing = pairs(&cpu).symmetric_difference(&pairs(&on_gpu)).count();
    stage("reciprocal_nn", cpu_s, gpu_s, differing as f64);

    // The simulator camera: CPU ray caster against the render pipeline, on the house's default
    // start pose; the difference is the largest depth difference (metres), or +inf if any instance
    // id differs.
    let scene = args
        .render_scene
        .parse::<mnav_sim::SceneSource>()?
        .build()
        .with_context(|| format!("building {}", args.render_scene))?;
    let pose = mnav_sim::route::default_start(&scene, &mnav_sim::robot::RobotSpec::default())
        .context("the render scene has no free start pose")?;
    let camera = CameraSpec::default();
    let gpu = std::sync::Arc::new(gpu);
    let mut cpu_renderer = Renderer::new();
    let mut gpu_renderer = mnav_gpu::GpuSceneRenderer::new(gpu.clone(), &scene)?;
    let (mut cpu_frame, mut gpu_frame) = (Frame::default(), Frame::default());
    let (cpu_s, ()) = timed(args.repeats, || {
        cpu_renderer.render(&scene, &camera, &pose, &mut cpu_frame);
        Ok(())
    })?;
    let (gpu_s, ()) = timed(args.repeats, || {
        Ok(gpu_renderer.render(&camera, &pose, &mut gpu_frame)?)
    })?;
    let diff = if cpu_frame.instance == gpu_frame.instance {
        max_abs_diff(&gpu_frame.depth, &cpu_frame.depth)
    } else {
        f64::INFINITY
    };
    stage("render", cpu_s, gpu_s, diff);

    let label = if adapter.software {
        "software adapter: a correctness backend, not a GPU"
    } else {
        "GPU"
    };
    println!("adapter: {adapter} — {label}");
    println!(
        "costmap stages {}x{}, {} sources, {} bridged pixels; reciprocal NN {}x{} pair, 24-dim; render {}x{} view of {}; GPU times include upload and read-back",
        args.width,
        args.height,
        args.sources,
        args.bridging_pixels,
        w,
        h,
        camera.width,
        camera.height,
        args.render_scene
    );
    println!("| stage | CPU (s) | GPU (s) | GPU/CPU | max abs diff |");
    println!("|---|---:|---:|---:|---:|");
    for (name, v) in &stages {
        let (c, g) = (
            v["cpu_seconds"].as_f64().unwrap_or(f64::NAN),
            v["gpu_seconds"].as_f64().unwrap_or(f64::NAN),
        );
        println!(
            "| {name} | {c:.4} | {g:.4} | {:.2} | {} |",
            g / c,
            v["max_abs_diff"]
        );
    }
    if args.json {
        print_json_line(&json!({
            "adapter": adapter.to_string(),
            "software": adapter.software,
            "stages": Value::Object(stages),
        }))?;
    }
    Ok(())
}
