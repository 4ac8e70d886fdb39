//! `bench nav --matcher mast3r`: the navigation loop with MASt3R (random weights in the released
//! shapes) on the CPU, per camera frame, both ways it can run: the whole network per pair, as the
//! loop did first (the self-pair for the frame's pointmap, then each of the 8 map frames with both
//! encoders and both heads), and the loop of encoded map frames (each map frame encoded once when
//! the localiser is made; per camera frame one encoding, the self-pair's decoders and head 1, and
//! one batch of 8 pairs whose heads compute only the descriptors). Same frames, same map, one run,
//! so the gain is a ratio within it.
//!
//! The map is the simulator's (its pointmaps exact); the network's random outputs make the matches
//! meaningless and the costmap may well be refused, but every frame does all the work.

use std::time::Instant;

use anyhow::Result;
use serde_json::{Value, json};

use mnav_nav::mast3r::{Mast3rLocaliser, Mast3rLoop, Mast3rService};
use mnav_nav::{CameraImage, Method, Pipeline, Sight};

use super::{BenchNavArgs, EpisodeFrames, median};
use crate::output::print_json_line;

/// Frames timed when `--frames` is not given.
const DEFAULT_FRAMES: usize = 3;

pub fn mast3r_nav(args: &BenchNavArgs) -> Result<()> {
    use mnav_sim::navigation::NavigationMap;

    let EpisodeFrames {
        scene,
        config,
        setup,
        sent,
        ..
    } = EpisodeFrames::render(args, args.frames.unwrap_or(DEFAULT_FRAMES))?;
    let clock = Instant::now();
    let model = mnav_matcher::Mast3r::with_random_weights(
        &mnav_matcher::Mast3rConfig::default(),
        &candle_core::Device::Cpu,
    )?;
    let service = std::sync::Arc::new(Mast3rService::new(model, args.mast3r_size, None));
    let build_seconds = clock.elapsed().as_secs_f64();
    let nav = NavigationMap::build(&scene, &setup, &config)?;
    let images: Vec<(Vec<u8>, u32, u32)> = nav
        .recording
        .frames
        .iter()
        .map(|f| (f.rgb.clone(), f.width, f.height))
        .collect();
    let decoded: Vec<image::RgbImage> = sent
        .iter()
        .map(|(jpeg, _)| Ok(image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)?.into_rgb8()))
        .collect::<Result<_>>()?;
    let hfov = f64::from(config.camera.hfov_degrees.to_radians());
    let mut results = serde_json::Map::new();
    let mut lines = Vec::new();
    let mut means = Vec::new();
    for mode in [Mast3rLoop::WholePairs, Mast3rLoop::Encoded] {
        let clock = Instant::now();
        let localiser = Mast3rLocaliser::with_loop(
            nav.map.clone(),
            nav.costs.clone(),
            nav.recording.run.clone(),
            &images,
            service.clone(),
            mode,
        )?;
        let load_seconds = clock.elapsed().as_secs_f64();
        let mut pipeline = Pipeline::new(Box::new(localiser), Method::PixelReact)?;
        let (mut totals, mut steady) = (
            Vec::with_capacity(decoded.len()),
            Vec::with_capacity(decoded.len()),
        );
        let mut localise = Vec::with_capacity(decoded.len());
        let mut encoding_map = 0.0;
        let mut refused = 0;
        for image in &decoded {
            let sight = Sight {
                image: Some(CameraImage {
                    rgb: image.as_raw(),
                    width: image.width(),
                    height: image.height(),
                    hfov: Some(hfov),
                    intrinsics: None,
                    depth: None,
                }),
                ground_truth: None,
            };
            let t = Instant::now();
            let step = pipeline.step(&sight, None, 10.0, 0.0);
            let total = t.elapsed().as_secs_f64();
            // A map frame is encoded once in the localiser's life (the first time it is matched).
            let encoding = step.timings.get("encode_map_frames").copied().unwrap_or(0.0);
            totals.push(total);
            steady.push(total - encoding);
            encoding_map += encoding;
            refused += usize::from(step.costmap.is_none());
            localise.extend(step.timings.get("localise_and_costmap").copied());
            std::hint::black_box(step.command);
        }
        let mean = steady.iter().sum::<f64>() / steady.len() as f64;
        means.push(mean);
        let name = match mode {
            Mast3rLoop::WholePairs => "whole_pairs",
            Mast3rLoop::Encoded => "encoded",
        };
        lines.push(format!(
            "{name}: {:.2} s per frame ({} frames, {refused} without a costmap; besides, {encoding_map:.1} s encoding \
             map frames the first time they were matched), localiser made in {load_seconds:.1} s ({} map frames)",
            mean,
            totals.len(),
            images.len()
        ));
        results.insert(
            name.into(),
            json!({
                "mean_seconds": mean,
                "median_seconds": median(&mut steady),
                "with_map_encodings_median_seconds": median(&mut totals),
                "map_encoding_seconds": encoding_map,
                "localise_median_seconds": median(&mut localise),
                "localiser_seconds": load_seconds,
                "refused": refused,
            }),
        );
    }
    let gain = means[0] / means[1];
    for line in &lines {
        println!("{line}");
    }
    println!(
        "MASt3R ViT-L/ViT-B at {} on the long side, random weights: the loop of encoded map frames is {gain:.2}× \
         faster per frame than the whole network per pair",
        args.mast3r_size
    );
    if args.json {
        print_json_line(&json!({
            "bench": "nav",
            "simd": mnav_core::simd::SimdPath::current().name(),
            "matcher": "mast3r",
            "scene": scene.name,
            "mast3r_size": args.mast3r_size,
            "map_frames": images.len(),
            "frames": decoded.len(),
            "model_build_seconds": build_seconds,
            "loops": Value::Object(results),
            "gain": gain,
        }))?;
    }
    Ok(())
}
