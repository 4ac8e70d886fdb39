//! `bench rgbd-map`: a recording's map built with the RGB-D matcher, stage by stage, as the server
//! builds it — the frames' colour and depth PNGs read back, features, pointmaps and the matches of
//! each frame with the next [`WINDOW`], the pixel graph.

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use mnav_core::{BuildOptions, ImageSize, PixelMap};
use mnav_server::maps::WINDOW;
use serde_json::json;

use crate::output::print_json_line;

#[derive(Debug, Args)]
pub struct BenchRgbdMapArgs {
    /// Scene whose teach route is recorded.
    #[arg(long, default_value = "procedural:10000:medium")]
    scene: mnav_sim::SceneSource,
    /// Episode seed (an Imitate task: its teach route is driven).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frames in the recording, spread evenly along the route.
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

pub fn rgbd_map(args: BenchRgbdMapArgs) -> Result<()> {
    use mnav_sim::episode::{Task, setup_episode};
    use mnav_sim::teach::TeachConfig;

    if cfg!(debug_assertions) {
        tracing::warn!("debug build: timings are not representative; use --release");
    }
    let scene = args.scene.build()?;
    let config = TeachConfig::default();
    let geodesics = mnav_sim::route::route_planner(&scene, &config.robot);
    let setup = setup_episode(&scene, &geodesics, &config, Task::Imitate, args.seed)?;
    let trajectory = &setup.teach_trajectory;
    let n = args.frames.clamp(2, trajectory.len().max(2));
    let poses: Vec<_> = (0..n)
        .filter_map(|i| trajectory.get(i * (trajectory.len() - 1) / (n - 1)).copied())
        .collect();
    // The recording on disk, as the recorder stores it (not timed).
    let dir = std::env::temp_dir().join(format!("mnav-bench-rgbd-map-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
    let result = (|| -> Result<serde_json::Value> {
        let mut renderer = mnav_sim::render::Renderer::new();
        let mut frame = mnav_sim::render::Frame::default();
        for (i, pose) in poses.iter().enumerate() {
            renderer.render(&scene, &config.camera, pose, &mut frame);
            let size = ImageSize::new(frame.width, frame.height);
            mnav_bundle::write_frame_png(&dir, i as u32, frame.width, frame.height, &frame.rgb)?;
            let depth = mnav_core::DepthImage::from_metres(size, frame.depth.clone())?;
            mnav_bundle::write_depth_png(&dir, i as u32, &depth)?;
        }
        let intrinsics = mnav_nav::rgbd::sim_intrinsics(&config.camera)?;
        let matcher = mnav_rgbd::RgbdMatcher::default();
        let total = Instant::now();
        let t = Instant::now();
        let mut images = Vec::with_capacity(poses.len());
        for i in 0..poses.len() as u32 {
            let path = dir
                .join(mnav_bundle::FRAMES_FOLDER)
                .join(mnav_bundle::frame_image_name(i));
            let rgb = image::open(&path)
                .with_context(|| path.display().to_string())?
                .to_rgb8();
            let depth =
                mnav_bundle::read_depth_png(&dir, i)?.with_context(|| format!("frame {i} has no depth"))?;
            images.push(mnav_rgbd::RgbdImage::new(
                depth.size(),
                rgb.into_raw(),
                depth.metres().to_vec(),
                intrinsics,
            )?);
        }
        let read = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let prepared = images
            .into_iter()
            .map(|image| matcher.prepare(image))
            .collect::<Result<Vec<_>, _>>()?;
        let features = t.elapsed().as_secs_f64();
        let t = Instant::now();
        // The frames' poses stand for the odometry the recorder stores with them.
        let run =
            mnav_nav::rgbd::match_frames(&matcher, &prepared, WINDOW, &[], 0, Some(&poses), &mut |_, _| {
                true
            })?
            .context("the build was not cancelled")?;
        let matching = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (map, _) = PixelMap::build_timed(&run, &BuildOptions::default())?;
        let graph = t.elapsed().as_secs_f64();
        let seconds = total.elapsed().as_secs_f64();
        let pairs = run.pairs.len();
        let matches: usize = run.pairs.iter().map(|p| p.matches.len()).sum();
        Ok(json!({
            "bench": "rgbd-map",
            "simd": mnav_core::simd::SimdPath::current().name(),
            "scene": scene.name,
            "frames": poses.len(),
            "width": config.camera.width,
            "height": config.camera.height,
            "window": WINDOW,
            "pairs": pairs,
            "matches": matches,
            "nodes": map.node_count(),
            "seconds": seconds,
            "stages": {"read_png": read, "features": features, "pointmaps_and_matches": matching, "graph": graph},
        }))
    })();
    let cleaned = std::fs::remove_dir_all(&dir);
    let report = result?;
    cleaned.with_context(|| format!("removing {}", dir.display()))?;
    println!(
        "rgbd map build: {} frames in {:.2} s (read {:.2}, features {:.2}, pointmaps + matches {:.2}, graph {:.2}); {} pairs, {} matches, {} nodes",
        report["frames"],
        report["seconds"].as_f64().unwrap_or(f64::NAN),
        report["stages"]["read_png"].as_f64().unwrap_or(f64::NAN),
        report["stages"]["features"].as_f64().unwrap_or(f64::NAN),
        report["stages"]["pointmaps_and_matches"]
            .as_f64()
            .unwrap_or(f64::NAN),
        report["stages"]["graph"].as_f64().unwrap_or(f64::NAN),
        report["pairs"],
        report["matches"],
        report["nodes"],
    );
    if args.json {
        print_json_line(&report)?;
    }
    Ok(())
}
