//! `mast3r-nav sim …`: the simulator from the command line.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use mnav_bundle::Intrinsics;
use mnav_nav::{Episode, Method};
use mnav_sim::SceneSource;
use mnav_sim::oracle::{NoiseModel, NoisePreset};
use mnav_sim::robot::RobotSpec;
use mnav_sim::route::teach_route;
use mnav_sim::teach::{TeachConfig, drive_path, keyframes, record_teach};
use serde_json::json;

use crate::args::{CameraArgs, DriveArgs, ExportArgs, MapOptions};
use crate::output::{Stages, print_json_line};

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Drive a teach route through a scene and write it as a teach bundle (FORMATS.md).
    Bundle(SimBundleArgs),
    /// Run one episode headless: summary.json (success, SPL, ...) and topdown.png.
    Episode(SimEpisodeArgs),
    /// Write a procedural house as a mesh file (OBJ with its MTL and PNG atlas, or GLB), optionally
    /// on terrain, with storeys and without groups: test buildings for the importer.
    Export(SimExportArgs),
}

/// Runs a `sim` command.
pub fn run(command: SimCommand) -> Result<()> {
    match command {
        SimCommand::Bundle(a) => bundle(a),
        SimCommand::Episode(a) => episode(a),
        SimCommand::Export(a) => export(a),
    }
}

#[derive(Debug, Args)]
pub struct SimExportArgs {
    /// A procedural scene: procedural:SEED[:small|medium|large][?textures=interior|smooth].
    #[arg(long)]
    scene: SceneSource,
    /// Output file: NAME.obj (NAME.mtl and NAME.png are written beside it) or NAME.glb.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    export: ExportArgs,
    /// Print what was written as one JSON line.
    #[arg(long)]
    json: bool,
}

fn export(args: SimExportArgs) -> Result<()> {
    if matches!(args.scene, SceneSource::Mesh { .. }) {
        anyhow::bail!(
            "sim export writes procedural scenes; {:?} is already a mesh",
            args.scene
        );
    }
    let scene = args.scene.build()?;
    let options = args.export.options();
    let started = Instant::now();
    let summary = mnav_sim::export::export_scene(&scene, &options, &args.out)
        .with_context(|| format!("exporting {} to {}", scene.name, args.out.display()))?;
    let report = json!({
        "scene": scene.name,
        "files": summary.files,
        "triangles": summary.triangles,
        "groups": summary.groups,
        "atlas": summary.atlas,
        "floor_heights": summary.floor_heights,
        "seconds": started.elapsed().as_secs_f64(),
    });
    if args.json {
        print_json_line(&report)?;
    } else {
        for f in &summary.files {
            println!("{}", f.display());
        }
        println!(
            "{} triangles, {} groups, atlas {}x{}, floors at {:?} m",
            summary.triangles, summary.groups, summary.atlas[0], summary.atlas[1], summary.floor_heights
        );
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct SimBundleArgs {
    /// Scene: procedural:SEED[:small|medium|large] or mesh:PATH[?up=z&scale=0.01] (OBJ+MTL, glTF, GLB).
    #[arg(long)]
    scene: SceneSource,
    /// Output folder (must be empty or absent).
    #[arg(long)]
    out: PathBuf,
    /// Seed of the route and of the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Rooms the teach route visits after its start room.
    #[arg(long, default_value_t = 3)]
    rooms: usize,
    /// Oracle matcher noise: none or mast3r-like.
    #[arg(long, default_value = "none")]
    noise: NoisePreset,
    #[command(flatten)]
    camera: CameraArgs,
    /// Keyframe spacing while driving (metres).
    #[arg(long, default_value_t = 0.3)]
    keyframe_distance: f32,
    /// Matches each keyframe with this many following keyframes.
    #[arg(long, default_value_t = 3)]
    window: usize,
    /// Skip writing frames/NNNNNN.png.
    #[arg(long)]
    no_images: bool,
    /// Print one JSON line with counts and timings as the last line.
    #[arg(long)]
    json: bool,
}

pub fn bundle(args: SimBundleArgs) -> Result<()> {
    let mut stages = Stages::default();
    let clock = Instant::now();
    let scene = args.scene.build()?;
    let robot = RobotSpec::default();
    let geodesics = mnav_sim::route::route_planner(&scene, &robot);
    stages.insert("scene", clock.elapsed().as_secs_f64());
    let clock = Instant::now();
    let (start, path) = teach_route(&scene, &geodesics, &robot, args.seed, args.rooms)
        .with_context(|| format!("{}: no route between rooms was found", scene.name))?;
    let camera = args.camera.spec()?;
    let config = TeachConfig {
        camera,
        robot,
        keyframe_distance: args.keyframe_distance,
        window: args.window,
        noise: NoiseModel {
            preset: args.noise,
            seed: args.seed,
        },
        ..TeachConfig::default()
    };
    let trajectory = drive_path(&scene, &robot, start, &path, config.max_steps);
    let keys = keyframes(&trajectory, &config);
    stages.insert("drive", clock.elapsed().as_secs_f64());
    let clock = Instant::now();
    let recording = record_teach(&scene, &keys, &config);
    stages.insert("render_and_match", clock.elapsed().as_secs_f64());
    let clock = Instant::now();
    let f = f64::from(camera.focal());
    let [cx, cy] = camera.principal_point();
    let intrinsics = Intrinsics {
        fx: f,
        fy: f,
        cx: f64::from(cx),
        cy: f64::from(cy),
    };
    mnav_bundle::write_teach_bundle(
        &args.out,
        &recording.run,
        recording.goal.as_ref(),
        Some(intrinsics),
    )?;
    if !args.no_images {
        for (i, frame) in recording.frames.iter().enumerate() {
            mnav_bundle::write_frame_png(&args.out, i as u32, frame.width, frame.height, &frame.rgb)?;
        }
    }
    let route_length: f32 = trajectory
        .windows(2)
        .map(|w| (w[1].x - w[0].x).hypot(w[1].z - w[0].z))
        .sum();
    let sim = json!({
        "scene": scene.name,
        "seed": args.seed,
        "noise": args.noise.name(),
        "camera": {"width": camera.width, "height": camera.height, "hfov_degrees": camera.hfov_degrees,
                   "mount_height": camera.mount_height},
        "keyframes": keys.iter().map(|p| [p.x, p.z, p.yaw]).collect::<Vec<_>>(),
        "goal_instance": recording.goal_instance,
        "route_length": route_length,
    });
    let sim_path = args.out.join("sim.json");
    std::fs::write(&sim_path, serde_json::to_vec_pretty(&sim)?)
        .with_context(|| format!("writing {}", sim_path.display()))?;
    stages.insert("write", clock.elapsed().as_secs_f64());
    let matches: usize = recording.run.pairs.iter().map(|p| p.matches.len()).sum();
    let report = json!({
        "frames": recording.frames.len(),
        "pairs": recording.run.pairs.len(),
        "matches": matches,
        "route_length": route_length,
        "goal_instance": recording.goal_instance,
        "seconds": stages.into_map(),
    });
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "{}: {} keyframes over {:.1} m of {}, {} pairs, {} matches{}",
            args.out.display(),
            recording.frames.len(),
            route_length,
            scene.name,
            recording.run.pairs.len(),
            matches,
            if recording.goal.is_some() {
                ", goal object in the last frame"
            } else {
                ", no goal object in view"
            }
        );
        Ok(())
    }
}

#[derive(Debug, Args)]
pub struct SimEpisodeArgs {
    /// Scene: procedural:SEED[:small|medium|large] or mesh:PATH[?up=z&scale=0.01] (OBJ+MTL, glTF, GLB).
    #[arg(long)]
    scene: SceneSource,
    /// imitate, alt-goal, shortcut or reverse.
    #[arg(long)]
    task: mnav_sim::episode::Task,
    /// Who drives: expert (follows the geodesic shortest path), labels (the learnt controllers'
    /// ground-truth waypoints through their follower), pixelreact or wayobject (learnt), analytic
    /// (steers toward the lowest costs) or image-relative (drives toward the next teach image).
    #[arg(long, default_value = "expert")]
    controller: Method,
    /// Weights from `train fit` for a learnt controller (weights.safetensors or checkpoint.safetensors);
    /// default: the weights shipped in the binary (`weights/<controller>-<network>.safetensors`).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Oracle matcher noise for the map and the views: none or mast3r-like.
    #[arg(long, default_value = "none")]
    noise: NoisePreset,
    /// Output folder for summary.json and topdown.png.
    #[arg(long)]
    out: PathBuf,
    /// Seed of the teach route.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seed of the matcher noise (default: --seed). `eval` seeds house S's noise with S and its route
    /// with 0, so `--scene procedural:S:medium --seed 0 --noise-seed S --noise mast3r-like` replays
    /// one of its episodes.
    #[arg(long)]
    noise_seed: Option<u64>,
    /// Print the summary as one JSON line as the last line.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    drive: DriveArgs,
    #[command(flatten)]
    map: MapOptions,
}

pub fn episode(args: SimEpisodeArgs) -> Result<()> {
    use mnav_sim::episode::{run_episode, setup_episode};
    use mnav_sim::topdown::{DRIVEN_RED, FloorPlan, GOAL_GREEN, START_ORANGE, TEACH_BLUE};

    let scene = args.scene.build()?;
    let config = TeachConfig {
        noise: NoiseModel {
            preset: args.noise,
            seed: args.noise_seed.unwrap_or(args.seed),
        },
        loop_closure: args.map.loop_closure(),
        verify: args.map.verify(),
        ..TeachConfig::default()
    };
    let robot = config.robot;
    let geodesics = mnav_sim::route::robot_geodesics(&scene, &robot);
    let planner = mnav_sim::route::route_planner(&scene, &robot);
    let setup = setup_episode(&scene, &geodesics, &config, args.task, args.seed)?;
    let map = if args.controller.needs_map() {
        Some(
            args.map
                .matcher
                .build(&scene, &setup, &config)
                .with_context(|| format!("{}: building the episode's map", scene.name))?
                .with_submap(args.map.submap),
        )
    } else {
        None
    };
    let weights = match args.controller.cost_input() {
        Some(_) => Some(args.controller.weights(
            args.drive.network,
            args.weights.as_deref(),
            args.map.matcher.into(),
        )?),
        None => None,
    };
    let episode = Episode::new(&scene, &setup, &geodesics, robot).with_planner(&planner);
    let episode = match &map {
        Some(map) => episode.with_episode_map(map),
        None => episode,
    };
    let mut controller = args
        .controller
        .controller(&episode, &args.drive.options(weights))
        .with_context(|| format!("{}: {}", scene.name, args.controller))?;
    let (summary, driven) = run_episode(&scene, &geodesics, &robot, &setup, controller.as_mut());

    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let summary_path = args.out.join("summary.json");
    let mut value = serde_json::to_value(&summary)?;
    value["scene"] = json!(scene.name);
    value["seed"] = json!(args.seed);
    value["matcher"] = json!(args.map.matcher.name());
    value["goal"] = json!(setup.goal);
    value["goal_instance"] = json!(setup.goal_instance);
    value["start"] = json!([setup.start.x, setup.start.z, setup.start.yaw]);
    value["driven"] = json!(driven.iter().map(|p| [p.x, p.z, p.yaw]).collect::<Vec<_>>());
    mnav_core::atomic_write::write_atomic(&summary_path, &serde_json::to_vec_pretty(&value)?)
        .with_context(|| format!("writing {}", summary_path.display()))?;
    let mut plan = FloorPlan::new(&scene, 40.0);
    let teach: Vec<[f32; 2]> = setup.teach_trajectory.iter().map(|p| p.position()).collect();
    let path: Vec<[f32; 2]> = driven.iter().map(|p| p.position()).collect();
    // The map keeps the route up to its last kept keyframe (Alt Goal's ends at the goal's best
    // view); the rest of the teach drive is drawn thin.
    let mapped = setup.last_mapped_pose().map_or(teach.len(), |i| i + 1);
    plan.polyline(&teach, TEACH_BLUE, 1);
    plan.polyline(&teach[..mapped], TEACH_BLUE, 3);
    if let Some((_, footprint)) = scene
        .goal_objects()
        .into_iter()
        .find(|(i, _)| Some(*i) == setup.goal_instance)
    {
        let corners = [
            footprint.min,
            [footprint.max[0], footprint.min[1]],
            footprint.max,
            [footprint.min[0], footprint.max[1]],
            footprint.min,
        ];
        plan.polyline(&corners, GOAL_GREEN, 2);
    }
    plan.polyline(&path, DRIVEN_RED, 3);
    plan.disc(setup.start.position(), robot.radius, START_ORANGE);
    plan.disc(
        setup.goal,
        mnav_sim::episode::SUCCESS_DISTANCE.min(0.3),
        GOAL_GREEN,
    );
    let png = args.out.join("topdown.png");
    image::save_buffer(
        &png,
        &plan.image.rgb,
        plan.image.width,
        plan.image.height,
        image::ExtendedColorType::Rgb8,
    )
    .with_context(|| format!("writing {}", png.display()))?;
    if args.json {
        print_json_line(&value)
    } else {
        println!(
            "{} {} on {}: {} in {} steps, SPL {:.3}, soft SPL {:.3}, {:.2} m driven for {:.2} m shortest, {} collisions -> {}",
            summary.controller,
            summary.task,
            scene.name,
            if summary.success { "success" } else { "failure" },
            summary.steps,
            summary.spl,
            summary.soft_spl,
            summary.path_length,
            summary.shortest_path,
            summary.collisions,
            args.out.display()
        );
        Ok(())
    }
}
