//! `mast3r-nav bench …`: the benchmarks (release builds only give real numbers). `bench map`, here:
//! the map pipeline on synthetic scenes at the paper's scales.
//!
//! Table III's three scene sizes (178 / 417 / 639 frames, about 125 nodes per frame), Table II's
//! 24k-node comparison of intra-frame strategies, and the dense WayPixel costmap at 320×240 and
//! 512×384. Each timed stage runs `--repeats` times and the median is reported; the dense costmap is
//! also checked against the brute-force loop so the speed is never bought with a wrong answer.

mod gpu;
mod link;
mod mast3r_nav;
mod published;
mod rgbd_map;

use std::time::Instant;

use anyhow::{Result, ensure};
use clap::{Args, Subcommand};
use mnav_core::costmap::{dense_costmap_brute_force, min_plus_distance_at};
use mnav_core::synthetic::{SceneSpec, SyntheticScene, costed_query, synthetic_teach_run};
use mnav_core::{BuildOptions, ImageSize, IntraStrategy, Pixel, PixelMap, dense_costmap};
use serde_json::{Value, json};

use mnav_nav::rgbd::{EpisodeMatcher, RgbdLocaliser, RgbdMap};
use mnav_nav::{CameraImage, Method, OracleLocaliser, Pipeline, Sight};

use crate::output::print_json_line;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Map build, Dijkstra, dense costmaps and map size at the paper's scales (Tables II and III).
    Map(BenchMapArgs),
    /// Simulator rendering speed and geodesic queries.
    Sim(BenchSimArgs),
    /// A full-size MASt3R forward pass (random weights in the released shapes).
    Mast3r(BenchMast3rArgs),
    /// Camera frames across processes over zenoh: latency and drops.
    Link(link::BenchLinkArgs),
    /// The navigation loop per camera frame (frame → cmd_vel) with the oracle or the RGB-D matcher.
    Nav(BenchNavArgs),
    /// A recording's map built with the RGB-D matcher, stage by stage (200 frames by default).
    RgbdMap(rgbd_map::BenchRgbdMapArgs),
    /// GPU kernels (wgpu) beside the CPU code per stage: dense costmap, bridging costs, reciprocal NN.
    Gpu(gpu::BenchGpuArgs),
}

/// Runs a `bench` command.
pub fn run(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Map(a) => map(a),
        BenchCommand::Sim(a) => sim(a),
        BenchCommand::Mast3r(a) => mast3r(a),
        BenchCommand::Link(a) => link::link(a),
        BenchCommand::Nav(a) => nav(a),
        BenchCommand::RgbdMap(a) => rgbd_map::rgbd_map(a),
        BenchCommand::Gpu(a) => gpu::gpu(a),
    }
}

#[derive(Debug, Args)]
pub struct BenchMapArgs {
    /// Runs per timed stage (the median is reported).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Small scenes only (a smoke test of the benchmark itself, not the paper's scales).
    #[arg(long)]
    quick: bool,
    /// Print one JSON line with every figure as the last line.
    #[arg(long)]
    json: bool,
    /// Also time the published approach in Python (networkx + scipy + numpy, the script
    /// `backend/core/benches/published_map.py`) against ours on the same denser 178-frame bundle,
    /// in the same run, and check that both build the same graph (nodes, reachability, each
    /// frame's tree weight; how many nodes cost the same is reported).
    #[arg(long)]
    published: bool,
    /// The Python interpreter for `--published` (it needs numpy, scipy and networkx).
    #[arg(long, default_value = "python3", requires = "published")]
    python: String,
}

/// Correspondences per pair that give about 125 nodes per frame after ×10 subsampling (Table III).
const TABLE3_MATCHES_PER_PAIR: usize = 208;
/// Table II: 62 frames of about 390 nodes each, 24k nodes in all.
const TABLE2_FRAMES: usize = 62;
const TABLE2_MATCHES_PER_PAIR: usize = 670;

fn median_seconds(repeats: usize, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let clock = Instant::now();
            f();
            clock.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn scene(frames: usize, matches_per_pair: usize, quick: bool) -> SyntheticScene {
    let mut spec = SceneSpec::paper_scale(frames);
    spec.matches_per_pair = matches_per_pair;
    if quick {
        spec.size = ImageSize::new(160, 120);
    }
    synthetic_teach_run(&spec)
}

/// Figures of one build, and the map built (so callers need not build it again).
fn map_figures(scene: &SyntheticScene, options: &BuildOptions, repeats: usize) -> Result<(Value, PixelMap)> {
    let mut stage_runs: Vec<[f64; 4]> = Vec::new();
    let mut built = None;
    let build_seconds = median_seconds(repeats, || {
        if let Ok((map, t)) = PixelMap::build_timed(&scene.run, options) {
            stage_runs.push([t.nodes, t.intra, t.merge, t.csr]);
            built = Some(map);
        }
    });
    let Some(map) = built else {
        anyhow::bail!("building the synthetic map failed");
    };
    let stage = |k: usize| {
        let mut v: Vec<f64> = stage_runs.iter().map(|s| s[k]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let goal_pm = &scene.run.pointmaps[scene.goal.frame as usize];
    let sources = mnav_core::GoalSources::resolve(&map, &scene.goal, Some(goal_pm))?;
    let mut reachable = 0;
    let dijkstra_seconds = median_seconds(repeats, || {
        reachable = mnav_core::plan::dijkstra(map.graph(), &sources.nodes).reachable_count();
    });
    let bytes = map.to_bytes("").len();
    let elements = map.node_count() + map.edge_count();
    let figures = json!({
        "frames": map.frame_count(),
        "nodes": map.node_count(),
        "intra_edges": map.stats().intra_edges,
        "inter_edges": map.stats().inter_edges,
        "reachable_nodes": reachable,
        "build_seconds": build_seconds,
        "stage_seconds": {"nodes": stage(0), "intra": stage(1), "merge": stage(2), "csr": stage(3)},
        "dijkstra_seconds": dijkstra_seconds,
        "bytes": bytes,
        "bytes_per_node_plus_edge": bytes as f64 / elements.max(1) as f64,
    });
    Ok((figures, map))
}

/// Dense costmap of a query of `size` with about `matched` matched pixels costed through the map.
fn costmap_figures(
    scene: &SyntheticScene,
    map: &PixelMap,
    costs: &mnav_core::NodeCosts,
    size: ImageSize,
    matched: usize,
    repeats: usize,
) -> Result<Value> {
    let (query, sources) = costed_query(scene, map, costs, size, scene.poses.len() / 2, matched);
    ensure!(!sources.is_empty(), "the synthetic query has no costed matches");
    // The navigation loop computes a costmap every frame, so what matters is the steady state: the
    // first calls also pay for starting rayon's threads and growing their allocator arenas. Both
    // are reported: the first call, and the median after WARM_UP untimed calls.
    const WARM_UP: usize = 10;
    let clock = Instant::now();
    let mut fast = Some(dense_costmap(&query.pointmap, &sources));
    let first_seconds = clock.elapsed().as_secs_f64();
    for _ in 1..WARM_UP {
        fast = Some(dense_costmap(&query.pointmap, &sources));
    }
    // A ~2 ms call is at the mercy of one late thread wake-up on this 2-vCPU machine: a median of a
    // handful is noise, so this cheap stage always takes at least 41 runs.
    let seconds = median_seconds(repeats.max(41), || {
        fast = Some(dense_costmap(&query.pointmap, &sources))
    });
    let clock = Instant::now();
    let slow = dense_costmap_brute_force(&query.pointmap, &sources);
    let brute_seconds = clock.elapsed().as_secs_f64();
    let fast = fast.ok_or_else(|| anyhow::anyhow!("no costmap computed"))?;
    let max_abs_diff = fast
        .costs
        .iter()
        .zip(&slow.costs)
        .map(|(a, b)| if a == b { 0.0 } else { (a - b).abs() })
        .fold(0.0f32, f32::max);
    ensure!(
        max_abs_diff == 0.0,
        "dense costmap differs from brute force by {max_abs_diff}"
    );
    // The bridging step (Eq. 3) for the same matches, for completeness.
    let reference = &query.references[0];
    let map_pixels: Vec<Pixel> = reference.matches.iter().map(|m| m.1).collect();
    let frame_sources = map.frame_sources(reference.frame, costs);
    let bridge_seconds = median_seconds(repeats, || {
        min_plus_distance_at(
            &scene.run.pointmaps[reference.frame as usize],
            &map_pixels,
            &frame_sources,
        );
    });
    // The geometric verification of the query's matches, which the navigation loop runs before
    // the costs (every reference of the submap).
    let mut kept = 0;
    let verify_seconds = median_seconds(repeats, || {
        kept = query
            .references
            .iter()
            .map(|r| {
                let keep = mnav_core::verify_matches(
                    &query.pointmap,
                    &scene.run.pointmaps[r.frame as usize],
                    &r.matches,
                    &mnav_core::VerifyOptions::default(),
                );
                keep.iter().filter(|&&k| k).count()
            })
            .sum::<usize>();
    });
    let matches: usize = query.references.iter().map(|r| r.matches.len()).sum();
    Ok(json!({
        "width": size.width,
        "height": size.height,
        "matched_pixels": sources.len(),
        "verify_seconds": verify_seconds,
        "verify_matches": matches,
        "verify_kept": kept,
        "seconds": seconds,
        "first_call_seconds": first_seconds,
        "brute_force_seconds": brute_seconds,
        "speedup": brute_seconds / seconds,
        "max_abs_diff": max_abs_diff,
        "bridging_seconds": bridge_seconds,
    }))
}

pub fn map(args: BenchMapArgs) -> Result<()> {
    if cfg!(debug_assertions) {
        tracing::warn!("debug build: timings are not representative; use --release");
    }
    if args.published {
        published::check_python(&args.python)?;
    }
    let repeats = args.repeats;
    let table3_frames: &[usize] = if args.quick { &[24, 48] } else { &[178, 417, 639] };
    let mut table3 = Vec::new();
    let mut largest: Option<(SyntheticScene, PixelMap)> = None;
    for &frames in table3_frames {
        let scene = scene(frames, TABLE3_MATCHES_PER_PAIR, args.quick);
        let (plain, map) = map_figures(&scene, &BuildOptions::default(), repeats)?;
        let (merged, _) = map_figures(
            &scene,
            &BuildOptions {
                merge: true,
                ..BuildOptions::default()
            },
            repeats,
        )?;
        let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[scene.goal.frame as usize]))?;
        let clock = Instant::now();
        for f in 0..map.frame_count() as u32 {
            map.frame_costmap(f, &scene.run.pointmaps[f as usize], &costs);
        }
        let frame_costmaps_seconds = clock.elapsed().as_secs_f64();
        table3.push(
            json!({"emst": plain, "emst_merged": merged, "frame_costmaps_seconds": frame_costmaps_seconds}),
        );
        largest = Some((scene, map));
    }

    let table2_scene = scene(
        if args.quick { 12 } else { TABLE2_FRAMES },
        TABLE2_MATCHES_PER_PAIR,
        args.quick,
    );
    let mut table2 = serde_json::Map::new();
    for intra in IntraStrategy::ALL {
        let (figures, _) = map_figures(
            &table2_scene,
            &BuildOptions {
                intra,
                ..BuildOptions::default()
            },
            repeats,
        )?;
        table2.insert(intra.name().to_string(), figures);
    }
    drop(table2_scene);

    let Some((scene, map)) = largest else {
        anyhow::bail!("no Table III scene was generated");
    };
    let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[scene.goal.frame as usize]))?;
    let mut dense = Vec::new();
    for (w, h, m) in [(320, 240, 2000), (512, 384, 2000), (512, 384, 5000)] {
        dense.push(costmap_figures(
            &scene,
            &map,
            &costs,
            ImageSize::new(w, h),
            m,
            repeats,
        )?);
    }

    let mut report = json!({
        "bench": "map",
        "simd": mnav_core::simd::SimdPath::current().name(),
        "quick": args.quick,
        "repeats": repeats,
        "table3": table3,
        "table2": table2,
        "dense_costmap": dense,
    });
    if args.published {
        report["published"] = published::published(&args.python, repeats, args.quick)?;
    }
    print_tables(&report);
    if args.json {
        print_json_line(&report)?;
    }
    Ok(())
}

fn print_tables(report: &Value) {
    let ms = |v: &Value| v.as_f64().map(|s| format!("{:.2}", s * 1e3)).unwrap_or_default();
    // serde_json's Display ignores width, so cells go through strings.
    let n = |v: &Value| v.to_string();
    println!(
        "Table III scales (EMST, subsample 10; times in ms, median of {})",
        report["repeats"]
    );
    println!(
        "{:>7} {:>8} {:>8} {:>8} {:>9} {:>9} {:>9} {:>10} {:>12} {:>11}",
        "frames",
        "nodes",
        "edges",
        "build",
        "dijkstra",
        "merged",
        "dijk(m)",
        "bytes",
        "bytes/(n+e)",
        "frame-cmaps"
    );
    for row in report["table3"].as_array().into_iter().flatten() {
        let (p, m) = (&row["emst"], &row["emst_merged"]);
        let edges = p["intra_edges"].as_u64().unwrap_or(0) + p["inter_edges"].as_u64().unwrap_or(0);
        println!(
            "{:>7} {:>8} {:>8} {:>8} {:>9} {:>9} {:>9} {:>10} {:>12.2} {:>11}",
            n(&p["frames"]),
            n(&p["nodes"]),
            edges,
            ms(&p["build_seconds"]),
            ms(&p["dijkstra_seconds"]),
            n(&m["nodes"]),
            ms(&m["dijkstra_seconds"]),
            n(&p["bytes"]),
            p["bytes_per_node_plus_edge"].as_f64().unwrap_or(0.0),
            ms(&row["frame_costmaps_seconds"]),
        );
    }
    println!("\nTable II strategies (times in ms)");
    println!(
        "{:>11} {:>8} {:>12} {:>8} {:>8} {:>9} {:>10}",
        "strategy", "nodes", "intra edges", "build", "intra", "dijkstra", "bytes"
    );
    for (name, f) in report["table2"].as_object().into_iter().flatten() {
        println!(
            "{:>11} {:>8} {:>12} {:>8} {:>8} {:>9} {:>10}",
            name,
            n(&f["nodes"]),
            n(&f["intra_edges"]),
            ms(&f["build_seconds"]),
            ms(&f["stage_seconds"]["intra"]),
            ms(&f["dijkstra_seconds"]),
            n(&f["bytes"])
        );
    }
    println!("\nDense WayPixel costmap (Eq. 5; times in ms)");
    println!(
        "{:>9} {:>8} {:>8} {:>10} {:>12} {:>9} {:>9}",
        "size", "matched", "dense", "first call", "brute force", "speedup", "bridging"
    );
    for d in report["dense_costmap"].as_array().into_iter().flatten() {
        println!(
            "{:>9} {:>8} {:>8} {:>10} {:>12} {:>9.0} {:>9}",
            format!("{}x{}", d["width"], d["height"]),
            n(&d["matched_pixels"]),
            ms(&d["seconds"]),
            ms(&d["first_call_seconds"]),
            ms(&d["brute_force_seconds"]),
            d["speedup"].as_f64().unwrap_or(0.0),
            ms(&d["bridging_seconds"]),
        );
    }
    let p = &report["published"];
    if !p.is_null() {
        println!(
            "\nThe published approach in Python (networkx + scipy) on {} frames, {} nodes: build + Dijkstra \
             {} ms against ours {} ms: {:.0}x (same graph; {} / {} of the nodes cost the same within 1e-4)",
            n(&p["frames"]),
            n(&p["nodes"]),
            ms(&p["python_build_and_dijkstra_seconds"]),
            p["ours_build_and_dijkstra_seconds"]
                .as_array()
                .into_iter()
                .flatten()
                .map(ms)
                .collect::<Vec<_>>()
                .join(" / "),
            p["speedup"].as_f64().unwrap_or(0.0),
            n(&p["agreement"]["nodes_within_1e-4"]),
            n(&p["agreement"]["nodes"]),
        );
    }
}

#[derive(Debug, Args)]
pub struct BenchSimArgs {
    /// Scene to render.
    #[arg(long, default_value = "procedural:3:medium")]
    scene: mnav_sim::SceneSource,
    /// Frames to render.
    #[arg(long, default_value_t = 600)]
    frames: usize,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// Rendering speed on one core along a teach route, and geodesic map build and query times.
pub fn sim(args: BenchSimArgs) -> Result<()> {
    use mnav_sim::render::{CameraSpec, Frame, Renderer};
    use mnav_sim::robot::RobotSpec;
    use mnav_sim::teach::drive_path;

    if cfg!(debug_assertions) {
        tracing::warn!("debug build: timings are not representative; use --release");
    }
    let clock = Instant::now();
    let scene = args.scene.build()?;
    let load_seconds = clock.elapsed().as_secs_f64();
    let triangles = scene.mesh.as_ref().map_or(0, |m| m.triangles().len());
    let robot = RobotSpec::default();
    let clock = Instant::now();
    let geodesics = mnav_sim::route::route_planner(&scene, &robot);
    let geodesic_build_seconds = clock.elapsed().as_secs_f64();
    let (start, path) = mnav_sim::route::teach_route(&scene, &geodesics, &robot, 1, 4)
        .ok_or_else(|| anyhow::anyhow!("{}: no teach route", scene.name))?;
    let trajectory = drive_path(&scene, &robot, start, &path, 40_000);
    let poses: Vec<_> = trajectory
        .iter()
        .cycle()
        .step_by(3)
        .take(args.frames.max(1))
        .copied()
        .collect();
    let camera = CameraSpec::default();
    let mut renderer = Renderer::new();
    let mut frame = Frame::default();
    let clock = Instant::now();
    for pose in &poses {
        renderer.render(&scene, &camera, pose, &mut frame);
    }
    let render_seconds = clock.elapsed().as_secs_f64();
    let fps = poses.len() as f64 / render_seconds;
    // Geodesic queries between points of the route.
    let points: Vec<[f32; 2]> = trajectory.iter().step_by(10).map(|p| p.position()).collect();
    let mut queries = 0usize;
    let clock = Instant::now();
    for (i, a) in points.iter().enumerate() {
        for b in points.iter().skip(i + 1).step_by(7) {
            std::hint::black_box(geodesics.distance(*a, *b));
            queries += 1;
        }
    }
    let geodesic_seconds = clock.elapsed().as_secs_f64() / queries.max(1) as f64;
    let report = json!({
        "bench": "sim",
        "simd": mnav_core::simd::SimdPath::current().name(),
        "scene": scene.name,
        "boxes": scene.boxes.len(),
        "triangles": triangles,
        "collision_boxes": scene.collision.len(),
        "load_seconds": load_seconds,
        "width": camera.width,
        "height": camera.height,
        "frames": poses.len(),
        "fps_per_core": fps,
        "geodesic_build_seconds": geodesic_build_seconds,
        "geodesic_seconds": geodesic_seconds,
        "geodesic_queries": queries,
    });
    println!(
        "{}: {} boxes; RGB-D {}x{} at {:.0} frames/s on one core; geodesic map built in {:.1} ms, {:.1} µs per query",
        scene.name,
        scene.boxes.len(),
        camera.width,
        camera.height,
        fps,
        geodesic_build_seconds * 1e3,
        geodesic_seconds * 1e6
    );
    if args.json {
        print_json_line(&report)?;
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct BenchMast3rArgs {
    /// Image width and height (multiples of 16).
    #[arg(long, default_value_t = 512)]
    width: usize,
    #[arg(long, default_value_t = 384)]
    height: usize,
    /// Long side instead of --width / --height: SIZE × 3/4·SIZE (a multiple of 16 each).
    #[arg(long)]
    size: Option<usize>,
    /// Where the network runs: cpu, or wgpu (the WGSL kernels; --adapter picks the adapter).
    #[arg(long, value_enum, default_value = "cpu")]
    device: BenchDevice,
    /// The wgpu adapter: auto (a real GPU, an error without one) or software (lavapipe).
    #[arg(long, default_value = "auto")]
    adapter: mnav_gpu::AdapterChoice,
    /// Also time the navigation loop's work per camera frame with cached encodings: the
    /// self-pair and this many pairs decoded as one batch, heads computing only descriptors
    /// (0: not timed).
    #[arg(long, default_value_t = 0)]
    batch: usize,
    /// With --device wgpu: how the linear layers' weights are stored (auto: f16 on a real GPU
    /// with shader-f16, as `serve` does; f32 otherwise).
    #[arg(long, value_enum, default_value = "auto")]
    storage: BenchStorage,
    /// With --device wgpu: also run the pair on the CPU path and report each output's largest
    /// difference over its largest magnitude (held to 1e-3 with f32 weights) and element by
    /// element over 1 + |CPU value|.
    #[arg(long)]
    check: bool,
    /// Forward passes to time after one untimed warm-up pass (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// `bench mast3r --storage`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchStorage {
    Auto,
    F32,
    F16,
}

/// Where `bench mast3r` runs the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchDevice {
    Cpu,
    Wgpu,
}

/// A full-size MASt3R forward pass on one image pair, random weights in the released shapes, on
/// the CPU or on wgpu, stage by stage; with `--batch`, the navigation loop's work per frame too.
pub fn mast3r(args: BenchMast3rArgs) -> Result<()> {
    use candle_core::{Device, Tensor};
    use mnav_matcher::{Mast3rBackend, Mast3rConfig, random_weights};

    if cfg!(debug_assertions) {
        tracing::warn!("debug build: timings are not representative; use --release");
    }
    let (width, height) = match args.size {
        Some(s) => (s, (s * 3 / 4) / 16 * 16),
        None => (args.width, args.height),
    };
    ensure!(
        width > 0 && height > 0 && width % 16 == 0 && height % 16 == 0,
        "{width}x{height}: both sides must be non-zero multiples of 16"
    );
    let device = Device::Cpu;
    let config = Mast3rConfig::default();
    let clock = Instant::now();
    let weights = random_weights(&config, &device)?;
    let network = match args.device {
        BenchDevice::Cpu => {
            BenchNetwork::Cpu(Box::new(mnav_matcher::Mast3r::from_weights(&config, &weights)?))
        }
        BenchDevice::Wgpu => {
            let gpu = std::sync::Arc::new(mnav_gpu::GpuCompute::new(args.adapter)?);
            {
                let storage = match args.storage {
                    BenchStorage::F32 => mnav_gpu::nn::WeightStorage::F32,
                    BenchStorage::F16 => mnav_gpu::nn::WeightStorage::F16,
                    // As `serve --mast3r-device wgpu`.
                    BenchStorage::Auto => mnav_gpu::nn::WeightStorage::best_for(&gpu),
                };
                BenchNetwork::Gpu(Box::new(mnav_gpu::mast3r::GpuMast3r::load(
                    gpu, &config, &weights, storage,
                )?))
            }
        }
    };
    let build_seconds = clock.elapsed().as_secs_f64();
    let img1 = Tensor::randn(0f32, 0.5, (1, 3, height, width), &device)?;
    let img2 = Tensor::randn(0f32, 0.5, (1, 3, height, width), &device)?;
    let mut runs: Vec<(f64, Stages3, Option<u64>)> = Vec::new();
    // Pass 0 is the warm-up: the first pass also pays for growing the heap to its peak (page faults
    // of fresh memory, about 0.4 s per GiB on this machine), which steady-state matching does not.
    for _ in 0..=args.repeats.max(1) {
        let faults_before = minor_page_faults();
        let clock = Instant::now();
        let stages = network.forward(&img1, &img2, (height, width))?;
        let faults = match (faults_before, minor_page_faults()) {
            (Some(a), Some(b)) => Some(b.saturating_sub(a)),
            _ => None,
        };
        runs.push((clock.elapsed().as_secs_f64(), stages, faults));
    }
    let first_seconds = runs[0].0;
    let mut timed = runs.split_off(1);
    timed.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (total, stages, faults) = timed[timed.len() / 2];
    // The loop's work per camera frame, encodings cached (not timed).
    let looped = if args.batch > 0 {
        let backend: &dyn Mast3rBackend = network.backend();
        let query = backend.encode(&img1)?;
        let others: Vec<_> = (0..args.batch)
            .map(|k| {
                backend
                    .encode(&(&img2 * (1.0 - 0.01 * k as f64))?)
                    .map_err(anyhow::Error::from)
            })
            .collect::<Result<_>>()?;
        let refs: Vec<_> = others.iter().collect();
        let mut seconds = Vec::new();
        for _ in 0..=args.repeats.max(1) {
            let clock = Instant::now();
            std::hint::black_box(backend.self_geometry(&query)?);
            std::hint::black_box(backend.pair_descriptors(&query, &refs)?);
            seconds.push(clock.elapsed().as_secs_f64());
        }
        let mut timed = seconds.split_off(1);
        Some(median(&mut timed))
    } else {
        None
    };
    // The GPU's outputs against the CPU path's on the same pair.
    let parity = match (&network, args.check) {
        (BenchNetwork::Gpu(gpu), true) => {
            let cpu = mnav_matcher::Mast3r::from_weights(&config, &weights)?;
            let (ours, theirs) = (gpu.infer(&img1, &img2)?, cpu.infer(&img1, &img2)?);
            // Largest difference over the output's largest magnitude (the tensor's relative
            // error), and element by element over 1 + |value|.
            let worst = |a: &[f32], b: &[f32]| {
                let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE) as f64;
                let diff = |(x, y): (&f32, &f32)| ((x - y).abs()) as f64;
                let max_diff = a.iter().zip(b).map(diff).fold(0.0, f64::max);
                let elementwise = a
                    .iter()
                    .zip(b)
                    .map(|(x, y)| ((x - y).abs() / (1.0 + y.abs())) as f64)
                    .fold(0.0, f64::max);
                json!({"relative": max_diff / scale, "elementwise": elementwise})
            };
            let mut parity = serde_json::Map::new();
            for (view, o, t) in [
                ("view1", &ours.view1, &theirs.view1),
                ("view2", &ours.view2, &theirs.view2),
            ] {
                for (what, a, b) in [
                    ("pts3d", &o.pts3d, &t.pts3d),
                    ("conf", &o.conf, &t.conf),
                    ("desc", &o.desc, &t.desc),
                    ("desc_conf", &o.desc_conf, &t.desc_conf),
                ] {
                    parity.insert(format!("{view}.{what}"), json!(worst(a, b)));
                }
            }
            Some(parity)
        }
        _ => None,
    };
    drop(weights);
    let peak_resident = peak_resident_bytes();
    let report = json!({
        "bench": "mast3r",
        "simd": mnav_core::simd::SimdPath::current().name(),
        "device": network.describe(),
        "width": width,
        "height": height,
        "threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
        "build_seconds": build_seconds,
        "forward_seconds": total,
        "first_forward_seconds": first_seconds,
        "repeats": timed.len(),
        "encoder_seconds": stages.encoder,
        "decoder_seconds": stages.decoder,
        "backbone_seconds": stages.encoder + stages.decoder,
        "heads_seconds": stages.heads,
        "page_faults_per_forward": faults,
        "peak_resident_bytes": peak_resident,
        "batch": args.batch,
        "loop_seconds_per_frame": looped,
        "loop_seconds_per_pair": looped.map(|s| s / args.batch as f64),
        "parity_to_cpu": parity,
    });
    println!(
        "MASt3R ViT-L/ViT-B on {}, {width}x{height} pair, random weights: {:.2} s per forward, median of {} after a \
         warm-up ({:.2} s encoder, {:.2} s decoders, {:.2} s heads); first (cold) forward {:.2} s; {} page faults per forward; \
         peak resident {}",
        network.describe(),
        total,
        timed.len(),
        stages.encoder,
        stages.decoder,
        stages.heads,
        first_seconds,
        faults.map_or_else(|| "?".to_string(), |f| f.to_string()),
        peak_resident.map_or_else(
            || "?".to_string(),
            |b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
        ),
    );
    if let Some(s) = looped {
        println!(
            "the loop per camera frame, encodings cached: {s:.2} s for the self-pair and {} pairs ({:.3} s a pair)",
            args.batch,
            s / args.batch as f64
        );
    }
    if args.json {
        print_json_line(&report)?;
    }
    if let Some(parity) = &report["parity_to_cpu"].as_object() {
        let worst = parity
            .values()
            .filter_map(|v| v["relative"].as_f64())
            .fold(0.0, f64::max);
        let elementwise = parity
            .values()
            .filter_map(|v| v["elementwise"].as_f64())
            .fold(0.0, f64::max);
        println!(
            "largest difference to the CPU path over each output's largest magnitude: {worst:.2e} \
             (element by element, over 1 + |value|: {elementwise:.2e})"
        );
        // The bound holds f32 weights; f16 weights round each by up to 2⁻¹¹ (their
        // figures are reported, and bounded on the fixture in `tests/nn_parity.rs`).
        ensure!(
            matches!(&network, BenchNetwork::Gpu(g) if g.weight_storage() == mnav_gpu::nn::WeightStorage::F16)
                || worst <= 1e-3,
            "the GPU's outputs differ from the CPU path's by {worst:e} (> 1e-3)"
        );
    }
    Ok(())
}

/// Seconds of one forward's stages.
#[derive(Debug, Clone, Copy)]
struct Stages3 {
    encoder: f64,
    decoder: f64,
    heads: f64,
}

/// The network `bench mast3r` times.
enum BenchNetwork {
    Cpu(Box<mnav_matcher::Mast3r>),
    Gpu(Box<mnav_gpu::mast3r::GpuMast3r>),
}

impl BenchNetwork {
    fn backend(&self) -> &dyn mnav_matcher::Mast3rBackend {
        match self {
            Self::Cpu(m) => m.as_ref(),
            Self::Gpu(g) => g.as_ref(),
        }
    }

    fn describe(&self) -> String {
        self.backend().describe()
    }

    /// One whole forward of a pair (both images encoded, both decoders, both whole heads).
    fn forward(
        &self,
        img1: &candle_core::Tensor,
        img2: &candle_core::Tensor,
        hw: (usize, usize),
    ) -> Result<Stages3> {
        let backend = self.backend();
        let clock = Instant::now();
        let (e1, e2) = (backend.encode(img1)?, backend.encode(img2)?);
        let encoder = clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        let (o1, o2, decoder) = match self {
            Self::Cpu(m) => {
                let (v1, v2) = m.backbone().decode(&e1, &e2)?;
                let decoder = clock.elapsed().as_secs_f64();
                let (o1, o2) = m.heads(&v1, &v2)?;
                (o1, o2, decoder)
            }
            Self::Gpu(g) => {
                let (v1, v2) = g.decoder().decode(&e1, &e2)?;
                let decoder = clock.elapsed().as_secs_f64();
                let head = |k: usize, v| -> Result<mnav_matcher::HeadOutput> {
                    let h = g.head(k).ok_or_else(|| anyhow::anyhow!("no head {k}"))?;
                    Ok(h.forward(v, 0)?)
                };
                (head(1, &v1)?, head(2, &v2)?, decoder)
            }
        };
        let heads = clock.elapsed().as_secs_f64() - decoder;
        ensure!(o1.pts3d.len() == hw.0 * hw.1 * 3 && o2.conf.len() == hw.0 * hw.1);
        Ok(Stages3 {
            encoder,
            decoder,
            heads,
        })
    }
}

/// Minor page faults of this process so far (Linux `/proc/self/stat`, field 10); `None` elsewhere.
/// Each is a fresh page the kernel zeroed: the cost of memory the allocator handed back.
/// The process's peak resident memory so far (`VmHWM`; Linux only): the network's weights, the
/// forward's buffers and, until they are dropped, the weights it was built from.
fn peak_resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn minor_page_faults() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name (field 2) is in parentheses and may contain spaces: count after it.
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(7)?.parse().ok()
}

#[derive(Debug, Args)]
pub struct BenchNavArgs {
    /// Scene the episode is set up in.
    #[arg(long, default_value = "procedural:1:small")]
    scene: mnav_sim::SceneSource,
    /// Episode seed (an Imitate task: the teach route is the map).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frames per controller (default 200; 3 with MASt3R, whose whole-pair loop takes a minute
    /// or more a frame on a CPU at 512).
    #[arg(long)]
    frames: Option<usize>,
    /// What localises: the simulator's oracle (the view rendered at the ground-truth pose), the
    /// RGB-D matcher on the camera frame and its depth, or MASt3R (random weights in the released
    /// shapes: the time, not the path, is measured) with the loop of encoded map frames beside the
    /// whole network per pair.
    #[arg(long, value_enum, default_value = "oracle")]
    matcher: NavMatcher,
    /// Long side of MASt3R's input (the released model's is 512).
    #[arg(long, default_value_t = 512)]
    mast3r_size: u32,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// What localises in `bench nav`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum NavMatcher {
    Oracle,
    Rgbd,
    Mast3r,
}

/// The robot's camera frames along an Imitate episode's teach route, as the robot sends them
/// (JPEG, and 16UC1 depth), with their poses.
struct EpisodeFrames {
    scene: std::sync::Arc<mnav_sim::scene::Scene>,
    config: mnav_sim::teach::TeachConfig,
    setup: mnav_sim::episode::EpisodeSetup,
    poses: Vec<mnav_sim::render::Pose2>,
    sent: Vec<(Vec<u8>, mnav_robot::msgs::Image)>,
}

impl EpisodeFrames {
    fn render(args: &BenchNavArgs, frames: usize) -> Result<Self> {
        use mnav_sim::episode::{Task, setup_episode};

        let scene = std::sync::Arc::new(args.scene.build()?);
        let config = mnav_sim::teach::TeachConfig::default();
        let geodesics = mnav_sim::route::route_planner(&scene, &config.robot);
        let setup = setup_episode(&scene, &geodesics, &config, Task::Imitate, args.seed)?;
        let poses: Vec<_> = setup
            .teach_trajectory
            .iter()
            .step_by((setup.teach_trajectory.len() / frames.max(1)).max(1))
            .take(frames.max(1))
            .copied()
            .collect();
        let mut renderer = mnav_sim::render::Renderer::new();
        let mut sent = Vec::with_capacity(poses.len());
        for pose in &poses {
            let mut frame = mnav_sim::render::Frame::default();
            renderer.render(&scene, &config.camera, pose, &mut frame);
            let jpeg = mnav_server::media::jpeg(&frame.rgb, frame.width, frame.height)?;
            let size = mnav_core::ImageSize::new(frame.width, frame.height);
            let depth = mnav_core::DepthImage::from_metres(size, frame.depth)?;
            let depth = mnav_robot::depth::depth_to_image(Default::default(), &depth);
            sent.push((jpeg, depth));
        }
        Ok(Self {
            scene,
            config,
            setup,
            poses,
            sent,
        })
    }
}

/// The navigation loop's work per camera frame (frame → cmd_vel) at 320×240: JPEG decode (what
/// the robot link does; with the RGB-D matcher the 16UC1 depth image too), localisation (the
/// oracle renders the view at the ground-truth pose; the RGB-D matcher extracts features and
/// matches 8 map frames) + WayPixel costmap, the controller. The robot's frames along the route
/// are rendered and encoded before timing; they are processed back to back, so the rate is what
/// the loop could sustain.
pub fn nav(args: BenchNavArgs) -> Result<()> {
    use mnav_sim::navigation::NavigationMap;

    if cfg!(debug_assertions) {
        tracing::warn!("debug build: timings are not representative; use --release");
    }
    let matcher = match args.matcher {
        NavMatcher::Oracle => EpisodeMatcher::Oracle,
        NavMatcher::Rgbd => EpisodeMatcher::Rgbd,
        NavMatcher::Mast3r => return mast3r_nav::mast3r_nav(&args),
    };
    let EpisodeFrames {
        scene,
        config,
        setup,
        poses,
        sent,
    } = EpisodeFrames::render(&args, args.frames.unwrap_or(200))?;
    let k = mnav_nav::rgbd::sim_intrinsics(&config.camera)?;
    let intrinsics = [k.fx, k.fy, k.cx, k.cy].map(f64::from);
    let mut results = serde_json::Map::new();
    let mut lines = Vec::new();
    for method in [Method::Analytic, Method::PixelReact] {
        let (localiser, map_frames): (Box<dyn mnav_nav::Localiser>, usize) = match matcher {
            EpisodeMatcher::Oracle => {
                let nav = NavigationMap::build(&scene, &setup, &config)?;
                let frames = nav.recording.frames.len();
                (Box::new(OracleLocaliser::new(nav, scene.clone())), frames)
            }
            EpisodeMatcher::Rgbd => {
                let (nav, frames) =
                    RgbdMap::build_episode(&scene, &setup, &config, mnav_rgbd::RgbdMatcher::default())?;
                let count = frames.frames().len();
                let localiser = RgbdLocaliser::new(nav.map, nav.costs, nav.recording.run.pointmaps, frames);
                (Box::new(localiser), count)
            }
        };
        let mut pipeline = Pipeline::new(localiser, method)?;
        let mut stages: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
        let mut totals = Vec::with_capacity(poses.len());
        for (pose, (jpeg, depth)) in poses.iter().zip(&sent) {
            let t = Instant::now();
            let decoded = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)?.into_rgb8();
            let depth = match matcher {
                EpisodeMatcher::Rgbd => {
                    Some(mnav_robot::depth::depth_from_image(depth).map_err(anyhow::Error::msg)?)
                }
                EpisodeMatcher::Oracle => None,
            };
            let decode = t.elapsed().as_secs_f64();
            // What the server hands the agent: the camera frame (with its depth and intrinsics)
            // and, from the simulator, its ground-truth pose (only the oracle reads it).
            let sight = Sight {
                image: Some(CameraImage {
                    rgb: decoded.as_raw(),
                    width: decoded.width(),
                    height: decoded.height(),
                    hfov: Some(f64::from(config.camera.hfov_degrees.to_radians())),
                    intrinsics: Some(intrinsics),
                    depth: depth.as_ref(),
                }),
                ground_truth: Some(*pose),
            };
            let step = pipeline.step(&sight, None, 10.0, 0.0);
            totals.push(t.elapsed().as_secs_f64());
            stages.entry("decode".into()).or_default().push(decode);
            for (stage, seconds) in step.timings {
                stages.entry(stage).or_default().push(seconds);
            }
            std::hint::black_box(step.command);
        }
        let mean = totals.iter().sum::<f64>() / totals.len() as f64;
        let medians: serde_json::Map<String, Value> = stages
            .iter_mut()
            .map(|(k, v)| (k.clone(), json!(median(v))))
            .collect();
        lines.push(format!(
            "{method}: {:.1} frames/s back to back ({:.1} ms per frame; map of {map_frames} frames); median per stage (s): {}",
            1.0 / mean,
            mean * 1e3,
            Value::Object(medians.clone())
        ));
        results.insert(
            method.name().into(),
            json!({"rate_hz": 1.0 / mean, "mean_seconds": mean, "median_seconds": median(&mut totals), "stages": medians, "map_frames": map_frames}),
        );
    }
    for line in &lines {
        println!("{line}");
    }
    if args.json {
        print_json_line(&json!({
            "bench": "nav",
        "simd": mnav_core::simd::SimdPath::current().name(),
            "matcher": matcher.name(),
            "scene": scene.name,
            "width": config.camera.width,
            "height": config.camera.height,
            "frames": poses.len(),
            "controllers": results,
        }))?;
    }
    Ok(())
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied().unwrap_or(f64::NAN)
}
