//! `mast3r-nav train data`: labelled training samples (WayPixel and WayObject costmaps,
//! shortest-path waypoints) from procedural houses, and `--drives` along a policy's own drives.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use clap::Args;
use mnav_control::{CostInput, Sample, decode_shard, encode_shard};
use mnav_core::atomic_write::write_atomic;
use mnav_nav::NetworkSize;
use mnav_nav::controllers::DriveRecord;
use mnav_nav::predictor::view_sample;
use mnav_nav::rgbd::EpisodeMatcher;
use mnav_nav::{Episode, Method, MethodOptions, NavError};
use mnav_sim::SceneSource;
use mnav_sim::episode::{Task, run_episode, setup_episode};
use mnav_sim::navigation::{path_length, point_along, waypoint_labels};
use mnav_sim::oracle::NoiseModel;
use mnav_sim::render::{Frame, Pose2, Renderer};
use mnav_sim::robot::wrap_angle;
use mnav_sim::route::robot_geodesics;
use mnav_sim::teach::TeachConfig;
use serde_json::json;

use super::{FIRST_EVALUATION_SEED, Progress, Rng};
use crate::args::EpisodeArgs;
use crate::output::print_json_line;

#[derive(Debug, Args)]
pub struct TrainDataArgs {
    /// Folder for the shards (one per scene; existing shards are kept, so a run resumes).
    #[arg(long)]
    out: PathBuf,
    /// Number of procedural houses.
    #[arg(long, default_value_t = 40)]
    scenes: u64,
    /// First procedural seed (training seeds stay below 10,000).
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
    /// House size: small, medium or large.
    #[arg(long, default_value = "medium")]
    size: String,
    #[command(flatten)]
    episodes: EpisodeArgs,
    /// What builds the maps and costs the states: the simulator's oracle, or the RGB-D matcher on
    /// the rendered colour and depth (each state costed as if tracked there: the map frame its
    /// view overlaps most, by the true poses, and its true pose in it; a --policy drives with it).
    #[arg(long, value_enum, default_value = "oracle")]
    matcher: EpisodeMatcher,
    /// States per episode along the teach route, displaced sideways and turned.
    #[arg(long, default_value_t = 48)]
    states: usize,
    /// States per episode along the shortest path from the episode's start to its goal, displaced
    /// and turned: where a controller drives off the teach route (Alt Goal's last leg, Shortcut's
    /// shortcut, Reverse), which teach-route states never show it.
    #[arg(long, default_value_t = 32)]
    path_states: usize,
    /// Weights (from `train fit`) of a learnt controller that drives each episode first; states
    /// along its drive, labelled with the shortest path from there, become samples too (DAgger:
    /// the states a learnt controller gets itself into are where it needs labels).
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Costmap the --policy network reads: waypixel or wayobject.
    #[arg(long, default_value = "waypixel")]
    policy_input: CostInput,
    /// Network size of the --policy weights: small or published.
    #[arg(long, value_enum, default_value_t = NetworkSize::Small)]
    policy_network: NetworkSize,
    /// States per episode along the --policy drive.
    #[arg(long, default_value_t = 48)]
    policy_states: usize,
    /// Earlier views the --policy averages with the current one (default: what its weights were
    /// trained for).
    #[arg(long)]
    policy_context: Option<usize>,
    /// Instead of states, keep each --policy drive whole: every costed step, in order, labelled with
    /// the shortest path from where the robot was, one shard per house and task
    /// (`drive-SEED-TASK.mnds`), for `train context`.
    #[arg(long, requires = "policy")]
    drives: bool,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// Where a training state's base pose comes from.
#[derive(Clone, Copy)]
enum StateSource {
    TeachRoute,
    ShortestPath,
    PolicyDrive,
}

/// The controller whose drives are sampled too (`--policy`): its method and how it is made.
struct Policy {
    method: Method,
    options: MethodOptions,
}

impl Policy {
    /// The policy as `eval` drives it: stall recovery included, so the states are the ones the
    /// evaluated controller meets.
    fn controller<'a>(
        &self,
        episode: &Episode<'a>,
        record: Option<DriveRecord>,
    ) -> Result<Box<dyn mnav_sim::episode::Controller + 'a>> {
        let options = MethodOptions {
            record,
            ..self.options.clone()
        };
        Ok(self.method.controller(episode, &options)?)
    }
}

fn drive_path(dir: &Path, seed: u64, task: Task) -> PathBuf {
    dir.join(format!("drive-{seed:05}-{task}.mnds"))
}

/// `--drives`: each task's --policy drive in house `seed`, every costed step labelled, written to
/// its shard (tasks whose shard exists are kept). Returns (samples written, samples kept, skipped).
fn scene_drives(seed: u64, args: &TrainDataArgs, policy: &Policy) -> Result<(usize, usize, usize)> {
    let (mut written, mut kept, mut skipped) = (0, 0, 0);
    let mut todo = Vec::new();
    for &task in &args.episodes.tasks {
        let path = drive_path(&args.out, seed, task);
        match std::fs::read(&path).ok().map(|b| decode_shard(&b)) {
            Some(Ok(existing)) => kept += existing.len(),
            _ => todo.push((task, path)),
        }
    }
    if todo.is_empty() {
        return Ok((written, kept, skipped));
    }
    let (scene, config, geodesics) = training_house(seed, args)?;
    let robot = config.robot;
    for (task, path) in todo {
        let Ok(setup) = setup_episode(&scene, &geodesics, &config, task, seed) else {
            skipped += 1;
            continue;
        };
        let (Ok(map), Some(field)) = (
            args.matcher.build(&scene, &setup, &config),
            geodesics.distance_field(setup.goal),
        ) else {
            skipped += 1;
            continue;
        };
        let record = DriveRecord::default();
        let episode = Episode::new(&scene, &setup, &geodesics, robot).with_episode_map(&map);
        let mut controller = policy.controller(&episode, Some(record.clone()))?;
        run_episode(&scene, &geodesics, &robot, &setup, controller.as_mut());
        drop(controller);
        let samples: Vec<Sample> = record
            .take()
            .into_iter()
            .filter_map(|(pose, sample)| {
                let (waypoints, distance) = waypoint_labels(&field, &pose)?;
                Some(Sample {
                    waypoints,
                    distance,
                    ..sample
                })
            })
            .collect();
        write_atomic(&path, &encode_shard(&samples))
            .with_context(|| format!("writing {}", path.display()))?;
        written += samples.len();
    }
    Ok((written, kept, skipped))
}

/// Procedural house `seed` at `--size`, its teach configuration (`--noise`, seeded by the house)
/// and the robot's exact geodesic map.
fn training_house(
    seed: u64,
    args: &TrainDataArgs,
) -> Result<(
    mnav_sim::scene::Scene,
    TeachConfig,
    mnav_sim::geodesic::GeodesicMap,
)> {
    let scene = format!("procedural:{seed}:{}", args.size)
        .parse::<SceneSource>()?
        .build()?;
    let config = TeachConfig {
        noise: NoiseModel {
            preset: args.episodes.noise,
            seed,
        },
        ..TeachConfig::default()
    };
    let geodesics = robot_geodesics(&scene, &config.robot);
    Ok((scene, config, geodesics))
}

/// The samples of one procedural house.
fn scene_samples(seed: u64, args: &TrainDataArgs, policy: Option<&Policy>) -> Result<(Vec<Sample>, usize)> {
    let (scene, config, geodesics) = training_house(seed, args)?;
    let robot = config.robot;
    let mut renderer = Renderer::new();
    let mut frame = Frame::default();
    let mut samples = Vec::new();
    let mut skipped = 0;
    let mut rng = Rng::new(seed.wrapping_mul(0x5851_F42D_4C95_7F2D) ^ 0xA5A5);
    for &task in &args.episodes.tasks {
        let Ok(setup) = setup_episode(&scene, &geodesics, &config, task, seed) else {
            skipped += 1;
            continue;
        };
        let Ok(map) = args.matcher.build(&scene, &setup, &config) else {
            skipped += 1;
            continue;
        };
        let nav = &map.nav;
        let Some(field) = geodesics.distance_field(setup.goal) else {
            skipped += 1;
            continue;
        };
        let trajectory = &setup.teach_trajectory;
        let expert_path = field.path_from(setup.start.position()).unwrap_or_default();
        let expert_length = path_length(&expert_path);
        let driven = match policy {
            Some(p) => {
                let episode = Episode::new(&scene, &setup, &geodesics, robot).with_episode_map(&map);
                let mut controller = p.controller(&episode, None)?;
                run_episode(&scene, &geodesics, &robot, &setup, controller.as_mut()).1
            }
            None => Vec::new(),
        };
        let policy_states = if driven.is_empty() { 0 } else { args.policy_states };
        for k in 0..args.states + args.path_states + policy_states {
            let source = if k < args.states {
                StateSource::TeachRoute
            } else if k < args.states + args.path_states {
                if expert_path.len() < 2 {
                    StateSource::TeachRoute
                } else {
                    StateSource::ShortestPath
                }
            } else {
                StateSource::PolicyDrive
            };
            let (base, turn) = match source {
                // A pose the policy drove through, as it was (displaced and turned below).
                StateSource::PolicyDrive => (driven[rng.below(driven.len())], 0.0),
                StateSource::TeachRoute => {
                    // A teach pose; Reverse also trains on states facing back along the route, as its
                    // episodes start.
                    let flip = task == Task::Reverse && rng.next_f32() < 0.5;
                    let turn = if flip { std::f32::consts::PI } else { 0.0 };
                    (trajectory[rng.below(trajectory.len())], turn)
                }
                StateSource::ShortestPath => {
                    // A pose on the shortest path to the goal, facing along it; one in five is turned
                    // far off so that the network also learns to recover from large heading errors.
                    let (p, tangent) = point_along(&expert_path, rng.next_f32() * expert_length);
                    let t = tangent.unwrap_or(setup.start.forward());
                    let turn = if rng.next_f32() < 0.2 {
                        rng.symmetric(std::f32::consts::FRAC_PI_2)
                    } else {
                        0.0
                    };
                    let base = Pose2 {
                        x: p[0],
                        z: p[1],
                        yaw: t[1].atan2(t[0]),
                    };
                    (base, turn)
                }
            };
            // Pushed up to 0.4 m sideways and turned up to ±35° (plus the turn above).
            let side = rng.symmetric(0.4);
            let right = base.right();
            let pose = Pose2 {
                x: base.x + right[0] * side,
                z: base.z + right[1] * side,
                yaw: wrap_angle(base.yaw + rng.symmetric(35f32.to_radians()) + turn),
            };
            if !geodesics.is_free(pose.position()) {
                continue;
            }
            let Some((waypoints, distance)) = waypoint_labels(&field, &pose) else {
                continue;
            };
            let index = (seed << 20) ^ ((task as u64) << 16) ^ k as u64;
            let view = match &map.rgbd {
                None => nav
                    .observe(&scene, &mut renderer, &mut frame, &pose, index)
                    .map_err(NavError::from),
                Some(rgbd) => {
                    renderer.render(&scene, &config.camera, &pose, &mut frame);
                    rgbd.costmap_at(nav, &frame, &pose, &mnav_core::CpuMinPlus)
                }
            };
            let Ok(view) = view else {
                continue;
            };
            samples.push(Sample {
                waypoints,
                distance,
                ..view_sample(&frame, &view.costmap)
            });
        }
    }
    Ok((samples, skipped))
}

fn shard_path(dir: &Path, seed: u64) -> PathBuf {
    dir.join(format!("scene-{seed:05}.mnds"))
}

pub fn data(args: TrainDataArgs) -> Result<()> {
    ensure!(args.scenes > 0, "--scenes must be at least 1");
    let last = args.first_seed + args.scenes - 1;
    if last >= FIRST_EVALUATION_SEED {
        bail!(
            "training seeds must stay below {FIRST_EVALUATION_SEED} (held out for evaluation); {}..={last} crosses it",
            args.first_seed
        );
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let policy = match &args.policy {
        Some(path) => Some(Policy {
            method: match args.policy_input {
                CostInput::WayPixel => Method::PixelReact,
                CostInput::WayObject => Method::WayObject,
            },
            options: MethodOptions {
                network: args.policy_network,
                weights: Some(
                    std::fs::read(path)
                        .with_context(|| format!("reading {}", path.display()))?
                        .into(),
                ),
                context: args.policy_context,
                recovery: true,
                name: Some("policy".into()),
                record: None,
            },
        }),
        None => None,
    };
    let clock = Instant::now();
    let mut progress = Progress::new("train data", args.scenes as usize);
    let (mut written, mut kept, mut samples_total, mut skipped_total) = (0usize, 0usize, 0usize, 0usize);
    for seed in args.first_seed..=last {
        if let (true, Some(policy)) = (args.drives, policy.as_ref()) {
            let (new, old, skipped) = scene_drives(seed, &args, policy)?;
            samples_total += new + old;
            skipped_total += skipped;
            if new > 0 {
                written += 1
            } else {
                kept += 1
            }
            progress.advance(&format!("({new} new drive samples in scene {seed})"));
            continue;
        }
        let path = shard_path(&args.out, seed);
        if path.exists() {
            let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
            if let Ok(existing) = decode_shard(&bytes) {
                samples_total += existing.len();
                kept += 1;
                progress.advance(&format!("(scene {seed} already done)"));
                continue;
            }
            tracing::warn!("{}: unreadable, generating it again", path.display());
        }
        let (samples, skipped) = scene_samples(seed, &args, policy.as_ref())?;
        write_atomic(&path, &encode_shard(&samples))
            .with_context(|| format!("writing {}", path.display()))?;
        samples_total += samples.len();
        skipped_total += skipped;
        written += 1;
        progress.advance(&format!("({} samples in scene {seed})", samples.len()));
    }
    let report = json!({
        "out": args.out,
        "scenes": args.scenes,
        "first_seed": args.first_seed,
        "noise": args.episodes.noise.name(),
        "matcher": args.matcher.name(),
        "shards_written": written,
        "shards_kept": kept,
        "samples": samples_total,
        "episodes_skipped": skipped_total,
        "seconds": clock.elapsed().as_secs_f64(),
    });
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "{}: {samples_total} samples from {} houses (seeds {}..={last}, {} noise), {skipped_total} episodes could not be set up",
            args.out.display(),
            args.scenes,
            args.first_seed,
            args.episodes.noise.name()
        );
        Ok(())
    }
}
