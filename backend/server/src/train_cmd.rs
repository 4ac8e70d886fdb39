//! `mast3r-nav train data` (training samples from procedural houses) and `mast3r-nav train fit`
//! (Adam on those samples, checkpoints, a loss curve).

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use candle_core::Tensor;
use clap::Args;
use mnav_control::{
    AdamConfig, CONTEXT_METADATA, CostInput, PixelReactConfig, Sample, Trainer, average_weights,
    context_means, decode_shard, encode_shard, load_network, weights_context,
};
use mnav_core::atomic_write::write_atomic;
use mnav_sim::SceneSource;
use mnav_sim::episode::{Task, run_episode, setup_episode};
use mnav_sim::navigation::{NavigationMap, path_length, point_along, waypoint_labels};
use mnav_sim::oracle::{NoiseModel, NoisePreset};
use mnav_sim::render::{Frame, Pose2, Renderer};
use mnav_sim::robot::wrap_angle;
use mnav_sim::route::robot_geodesics;
use mnav_sim::teach::TeachConfig;
use serde_json::json;

use crate::controllers::{DriveRecord, LearntController, view_sample};
use crate::output::print_json_line;

/// Procedural seeds at or above this are held out for evaluation.
pub const FIRST_EVALUATION_SEED: u64 = 10_000;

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
    /// Oracle matcher noise: none or mast3r-like.
    #[arg(long, default_value = "mast3r-like")]
    noise: NoisePreset,
    /// Tasks whose teach routes and goals the samples come from.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "imitate,alt-goal,shortcut,reverse"
    )]
    tasks: Vec<Task>,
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
    #[arg(long, default_value = "small")]
    policy_network: String,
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

/// SplitMix64: a small seeded generator for the state perturbations.
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in `[-a, a]`.
    fn symmetric(&mut self, a: f32) -> f32 {
        (2.0 * self.next_f32() - 1.0) * a
    }

    fn below(&mut self, n: usize) -> usize {
        ((self.next_f32() * n as f32) as usize).min(n.saturating_sub(1))
    }
}

/// A progress line on stderr, redrawn in place on a terminal, every 10% otherwise.
struct Progress {
    label: &'static str,
    total: usize,
    done: usize,
    start: Instant,
    tty: bool,
    last_decile: usize,
}

impl Progress {
    fn new(label: &'static str, total: usize) -> Self {
        Self {
            label,
            total: total.max(1),
            done: 0,
            start: Instant::now(),
            tty: std::io::stderr().is_terminal(),
            last_decile: 0,
        }
    }

    fn advance(&mut self, note: &str) {
        self.done += 1;
        let fraction = self.done as f64 / self.total as f64;
        let elapsed = self.start.elapsed().as_secs_f64();
        let eta = elapsed / fraction - elapsed;
        let width = 30;
        let filled = ((fraction * width as f64) as usize).min(width);
        let line = format!(
            "{} [{}{}] {}/{} {:.0}s elapsed, {:.0}s left {}",
            self.label,
            "#".repeat(filled),
            " ".repeat(width - filled),
            self.done,
            self.total,
            elapsed,
            eta,
            note
        );
        let decile = (fraction * 10.0) as usize;
        if self.tty {
            eprint!("\r{line}\x1b[K");
            if self.done == self.total {
                eprintln!();
            }
        } else if decile > self.last_decile || self.done == self.total {
            eprintln!("{line}");
        }
        self.last_decile = decile;
    }
}

/// Where a training state's base pose comes from.
#[derive(Clone, Copy)]
enum StateSource {
    TeachRoute,
    ShortestPath,
    PolicyDrive,
}

/// The controller whose drives are sampled too (`--policy`): its weights and network size.
struct Policy {
    weights: Vec<u8>,
    network: PixelReactConfig,
    input: CostInput,
    context: Option<usize>,
}

impl Policy {
    /// The policy as `eval` drives it: stall recovery included, so the states are the ones the
    /// evaluated controller meets.
    fn controller<'a>(
        &self,
        scene: &'a mnav_sim::scene::Scene,
        nav: &'a NavigationMap,
        record: Option<DriveRecord>,
    ) -> Result<Box<dyn mnav_sim::episode::Controller + 'a>> {
        let mut controller =
            LearntController::new("policy", scene, nav, &self.weights, &self.network, self.input)?
                .with_context_override(self.context);
        if let Some(record) = record {
            controller = controller.recording(record);
        }
        Ok(crate::controllers::with_recovery(Box::new(controller), false))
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
    for &task in &args.tasks {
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
        let (Ok(nav), Some(field)) = (
            NavigationMap::build(&scene, &setup, &config),
            geodesics.distance_field(setup.goal),
        ) else {
            skipped += 1;
            continue;
        };
        let record = DriveRecord::default();
        let mut controller = policy.controller(&scene, &nav, Some(record.clone()))?;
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
            preset: args.noise,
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
    let mut rng = Rng(seed.wrapping_mul(0x5851_F42D_4C95_7F2D) ^ 0xA5A5);
    for &task in &args.tasks {
        let Ok(setup) = setup_episode(&scene, &geodesics, &config, task, seed) else {
            skipped += 1;
            continue;
        };
        let Ok(nav) = NavigationMap::build(&scene, &setup, &config) else {
            skipped += 1;
            continue;
        };
        let Some(field) = geodesics.distance_field(setup.goal) else {
            skipped += 1;
            continue;
        };
        let trajectory = &setup.teach_trajectory;
        let expert_path = field.path_from(setup.start.position()).unwrap_or_default();
        let expert_length = path_length(&expert_path);
        let driven = match policy {
            Some(p) => {
                let mut controller = p.controller(&scene, &nav, None)?;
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
            let Ok(view) = nav.observe(&scene, &mut renderer, &mut frame, &pose, index) else {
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
            weights: std::fs::read(path).with_context(|| format!("reading {}", path.display()))?,
            network: network_config(&args.policy_network)?,
            input: args.policy_input,
            context: args.policy_context,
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
        "noise": args.noise.name(),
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
            args.noise.name()
        );
        Ok(())
    }
}

#[derive(Debug, Args)]
pub struct TrainFitArgs {
    /// Folder of shards from `train data`.
    #[arg(long)]
    data: PathBuf,
    /// Folder for checkpoint.safetensors (the last epoch, for --resume), best.safetensors (the epoch
    /// with the least validation loss), weights.safetensors (= best at the end), loss.csv, loss.png.
    #[arg(long)]
    out: PathBuf,
    /// Costmap the controller reads: waypixel (PixelReact) or wayobject (ObjectReact).
    #[arg(long, default_value = "waypixel")]
    input: CostInput,
    /// Network size: small (for CPU training) or published.
    #[arg(long, default_value = "small")]
    network: String,
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 7e-4)]
    learning_rate: f64,
    /// Seed of the initialisation, the shuffles and the validation split.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Fraction of samples held out to report validation loss.
    #[arg(long, default_value_t = 0.05)]
    validation: f64,
    /// Probability that a training sample is used as its mirror image (left and right swapped, see
    /// `Sample::mirrored`) in an epoch; 0 disables the augmentation.
    #[arg(long, default_value_t = 0.5)]
    mirror: f32,
    /// Continue from OUT/checkpoint.safetensors if it exists.
    #[arg(long)]
    resume: bool,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

pub fn network_config(name: &str) -> Result<PixelReactConfig> {
    match name {
        "small" => Ok(PixelReactConfig::small()),
        "published" => Ok(PixelReactConfig::published()),
        _ => bail!("unknown network {name:?} (expected small or published)"),
    }
}

/// Every sample of every shard in `dir`, in file-name order.
fn load_samples(dir: &Path) -> Result<Vec<Sample>> {
    let mut samples = Vec::new();
    for p in &shard_paths(dir)? {
        let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
        samples.extend(decode_shard(&bytes).with_context(|| format!("{}", p.display()))?);
    }
    Ok(samples)
}

/// The `.mnds` shards in `dir`, in file-name order (at least one).
fn shard_paths(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mnds"))
        .collect();
    paths.sort();
    ensure!(
        !paths.is_empty(),
        "{}: no .mnds shards (make them with `mast3r-nav train data`)",
        dir.display()
    );
    Ok(paths)
}

/// Fisher–Yates with the data generator's SplitMix64.
fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        items.swap(i, rng.below(i + 1));
    }
}

pub fn fit(args: TrainFitArgs) -> Result<()> {
    let config = network_config(&args.network)?;
    ensure!(
        args.batch >= 2,
        "--batch must be at least 2 (batch norm needs statistics)"
    );
    ensure!(
        (0.0..=1.0).contains(&args.mirror),
        "--mirror is a probability (0 to 1), got {}",
        args.mirror
    );
    let samples = load_samples(&args.data)?;
    let mut order: Vec<usize> = (0..samples.len()).collect();
    let mut rng = Rng(args.seed ^ 0x7E57);
    shuffle(&mut order, &mut rng);
    let held = ((samples.len() as f64 * args.validation.clamp(0.0, 0.5)) as usize).min(samples.len());
    let (validation, training) = order.split_at(held);
    ensure!(
        training.len() >= args.batch,
        "{} training samples, fewer than one batch of {}",
        training.len(),
        args.batch
    );
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let adam = AdamConfig {
        learning_rate: args.learning_rate,
        ..AdamConfig::default()
    };
    let mut trainer = Trainer::new(&config, adam, args.seed)?;
    let checkpoint = args.out.join("checkpoint.safetensors");
    let mut history: Vec<(usize, f32, Option<f32>)> = Vec::new();
    let mut first_epoch = 0;
    if args.resume && checkpoint.exists() {
        let bytes =
            std::fs::read(&checkpoint).with_context(|| format!("reading {}", checkpoint.display()))?;
        let meta = trainer
            .restore(&bytes)
            .with_context(|| format!("{}", checkpoint.display()))?;
        first_epoch = meta
            .get("epoch")
            .and_then(|e| e.parse::<usize>().ok())
            .map_or(0, |e| e + 1);
        if let Some(h) = meta.get("history") {
            history = serde_json::from_str(h).unwrap_or_default();
        }
        tracing::info!("resumed at epoch {first_epoch}, step {}", trainer.step);
    }
    let batches_per_epoch = training.len() / args.batch;
    let clock = Instant::now();
    let mut progress = Progress::new(
        "train fit",
        batches_per_epoch * args.epochs.saturating_sub(first_epoch),
    );
    for epoch in first_epoch..args.epochs {
        let mut epoch_order = training.to_vec();
        let mut epoch_rng = Rng(args.seed ^ (epoch as u64 + 1).wrapping_mul(0x9E37));
        shuffle(&mut epoch_order, &mut epoch_rng);
        let mut mirror_rng = Rng(args.seed ^ (epoch as u64 + 1).wrapping_mul(0xA24B_AED4));
        let mut sum = 0f64;
        for (b, chunk) in epoch_order.chunks_exact(args.batch).enumerate() {
            let mirrored: Vec<Option<Sample>> = chunk
                .iter()
                .map(|&i| (mirror_rng.next_f32() < args.mirror).then(|| samples[i].mirrored()))
                .collect();
            let batch: Vec<&Sample> = chunk
                .iter()
                .zip(&mirrored)
                .map(|(&i, m)| m.as_ref().unwrap_or(&samples[i]))
                .collect();
            let loss = trainer.train_step(&batch, args.input)?;
            sum += f64::from(loss);
            progress.advance(&format!("epoch {} loss {:.4}", epoch + 1, sum / (b + 1) as f64));
        }
        let train_loss = (sum / batches_per_epoch.max(1) as f64) as f32;
        let validation_loss = if validation.is_empty() {
            None
        } else {
            let mut total = 0f64;
            let chunks: Vec<&[usize]> = validation.chunks(args.batch.max(2)).collect();
            for chunk in &chunks {
                let batch: Vec<&Sample> = chunk.iter().map(|&i| &samples[i]).collect();
                total += f64::from(trainer.evaluate(&batch, args.input)?) * batch.len() as f64;
            }
            Some((total / validation.len() as f64) as f32)
        };
        // The best epoch by validation loss so far (training loss without validation samples);
        // its weights are kept in best.safetensors and become weights.safetensors at the end.
        let score = |h: &(usize, f32, Option<f32>)| h.2.unwrap_or(h.1);
        let best_so_far = history.iter().map(score).fold(f32::INFINITY, f32::min);
        history.push((epoch + 1, train_loss, validation_loss));
        let best_path = args.out.join("best.safetensors");
        if score(&(epoch + 1, train_loss, validation_loss)) < best_so_far || !best_path.exists() {
            write_atomic(&best_path, &trainer.weights_bytes()?)
                .with_context(|| format!("writing {}", best_path.display()))?;
        }
        let mut meta = BTreeMap::new();
        meta.insert("epoch".to_string(), epoch.to_string());
        meta.insert("history".to_string(), serde_json::to_string(&history)?);
        meta.insert("input".to_string(), args.input.name().to_string());
        meta.insert("network".to_string(), args.network.clone());
        meta.insert("config".to_string(), serde_json::to_string(&config)?);
        write_atomic(&checkpoint, &trainer.checkpoint_bytes(&meta)?)
            .with_context(|| format!("writing {}", checkpoint.display()))?;
        write_loss_files(&args.out, &history)?;
    }
    let weights = args.out.join("weights.safetensors");
    let best_path = args.out.join("best.safetensors");
    let best = std::fs::read(&best_path).with_context(|| format!("reading {}", best_path.display()))?;
    write_atomic(&weights, &best).with_context(|| format!("writing {}", weights.display()))?;
    let best_epoch = history
        .iter()
        .min_by(|a, b| a.2.unwrap_or(a.1).total_cmp(&b.2.unwrap_or(b.1)))
        .map(|h| h.0);
    let last = history.last().copied();
    let report = json!({
        "out": args.out,
        "input": args.input.name(),
        "network": args.network,
        "samples": samples.len(),
        "training_samples": training.len(),
        "validation_samples": validation.len(),
        "epochs": args.epochs,
        "steps": trainer.step,
        "best_epoch": best_epoch,
        "train_loss": last.map(|l| l.1),
        "validation_loss": last.and_then(|l| l.2),
        "seconds": clock.elapsed().as_secs_f64(),
    });
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "{}: {} epochs on {} samples, final loss {:.4} (validation {}) -> {}",
            args.input.name(),
            args.epochs,
            training.len(),
            last.map_or(f32::NAN, |l| l.1),
            last.and_then(|l| l.2)
                .map_or("-".to_string(), |v| format!("{v:.4}")),
            weights.display()
        );
        Ok(())
    }
}

#[derive(Debug, Args)]
pub struct TrainAverageArgs {
    /// Weights files (from `train fit` or `train context`) of one network size, two or more.
    #[arg(required = true, num_args = 2..)]
    weights: Vec<PathBuf>,
    /// Where the mean is written (atomically).
    #[arg(long)]
    out: PathBuf,
    /// Network size the files are for: small or published (the mean is checked to load into it).
    #[arg(long, default_value = "small")]
    network: String,
    /// Earlier views the mean's heads average with the current one (the `context` metadata); by
    /// default the inputs' own, which must then agree.
    #[arg(long)]
    context: Option<usize>,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// `train average`: the element-wise mean of weights files (see `mnav_control::average_weights`).
pub fn average(args: TrainAverageArgs) -> Result<()> {
    let network = network_config(&args.network)?;
    let files = args
        .weights
        .iter()
        .map(|p| std::fs::read(p).with_context(|| format!("reading {}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    let context = match args.context {
        Some(c) => c,
        None => {
            let contexts = files
                .iter()
                .zip(&args.weights)
                .map(|(bytes, p)| weights_context(bytes).with_context(|| format!("{}", p.display())))
                .collect::<Result<Vec<_>>>()?;
            ensure!(
                contexts.windows(2).all(|w| w[0] == w[1]),
                "the files were trained for different contexts ({contexts:?}); say which the mean is for with --context"
            );
            contexts[0]
        }
    };
    let mut metadata = BTreeMap::new();
    if context > 0 {
        metadata.insert(CONTEXT_METADATA.to_string(), context.to_string());
    }
    let slices: Vec<&[u8]> = files.iter().map(Vec::as_slice).collect();
    let mean = average_weights(&slices, metadata).context("averaging the weights")?;
    load_network(&network, &mean, &candle_core::Device::Cpu)
        .with_context(|| format!("the mean does not load into the {} network", args.network))?;
    write_atomic(&args.out, &mean).with_context(|| format!("writing {}", args.out.display()))?;
    let report = json!({
        "out": args.out,
        "inputs": args.weights,
        "context": context,
        "bytes": mean.len(),
    });
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "{}: the mean of {} weights files (context {context})",
            args.out.display(),
            args.weights.len()
        );
        Ok(())
    }
}

#[derive(Debug, Args)]
pub struct TrainContextArgs {
    /// Trained weights (from `train fit`) whose encoder is kept and whose MLP and heads are fitted.
    #[arg(long)]
    weights: PathBuf,
    /// Folder of drive shards from `train data --drives` (each shard one drive, steps in order).
    #[arg(long)]
    drives: PathBuf,
    /// Folder of single-state shards from `train data` too: each state counts as a view with no
    /// history (what the controller sees at its first step), so the heads keep working alone.
    #[arg(long)]
    data: Option<PathBuf>,
    /// At most this many single states from --data (a seeded random subset).
    #[arg(long, default_value_t = 40_000)]
    states: usize,
    /// Folder for weights.safetensors (the epoch with the least validation loss; its metadata
    /// records --context, which the controller then uses), loss.csv, loss.png and the embeddings
    /// (embeddings-HASH.safetensors, reused by a later run on the same weights, inputs and options).
    #[arg(long)]
    out: PathBuf,
    /// Costmap the controller reads: waypixel (PixelReact) or wayobject (ObjectReact).
    #[arg(long, default_value = "waypixel")]
    input: CostInput,
    /// Network size of --weights: small or published.
    #[arg(long, default_value = "small")]
    network: String,
    /// Earlier views averaged with the current one (the published 5).
    #[arg(long, default_value_t = 5)]
    context: usize,
    /// Passes over the rows (the heads are small: seconds each).
    #[arg(long, default_value_t = 20)]
    epochs: usize,
    /// Rows per Adam step.
    #[arg(long, default_value_t = 128)]
    batch: usize,
    /// Adam's learning rate (fresh moments).
    #[arg(long, default_value_t = 3e-4)]
    learning_rate: f64,
    /// Seed of the shuffles, the mirror choices and the validation split.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Fraction of drives (and of single states) held out for the validation loss.
    #[arg(long, default_value_t = 0.05)]
    validation: f64,
    /// Probability that a training row is taken from the mirrored drive (see `Sample::mirrored`).
    #[arg(long, default_value_t = 0.5)]
    mirror: f32,
    /// At most this many steps of each drive per epoch (drawn afresh each epoch; their context is
    /// still every earlier step), so that long drives (300 steps of a failing episode) weigh no
    /// more than short ones; default: every step.
    #[arg(long)]
    steps_per_drive: Option<usize>,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// Rows for the heads: the context-averaged embedding of each step (as seen and mirrored), its
/// targets, and whether the row is held out.
#[derive(Default)]
struct ContextRows {
    embeddings: Vec<Tensor>,
    mirrored: Vec<Tensor>,
    waypoints: Vec<f32>,
    mirrored_waypoints: Vec<f32>,
    distances: Vec<f32>,
    held_out: Vec<bool>,
    drive: Vec<u32>,
}

impl ContextRows {
    /// Adds the steps of drive `drive` (`previous` earlier views averaged), or independent states
    /// (`drive` [`NO_DRIVE`], `previous` 0: each row its own view); `held_out` per step.
    fn add(
        &mut self,
        trainer: &Trainer,
        steps: &[Sample],
        input: CostInput,
        previous: usize,
        drive: u32,
        held_out: &[bool],
    ) -> Result<()> {
        let mirrored: Vec<Sample> = steps.iter().map(Sample::mirrored).collect();
        for (source, out) in [(steps, &mut self.embeddings), (&mirrored[..], &mut self.mirrored)] {
            let mut parts = Vec::new();
            for chunk in source.chunks(256) {
                parts.push(trainer.embed(&chunk.iter().collect::<Vec<_>>(), input)?);
            }
            out.push(context_means(&Tensor::cat(&parts, 0)?, previous)?);
        }
        for ((s, m), &held) in steps.iter().zip(&mirrored).zip(held_out) {
            self.waypoints.extend(s.waypoints.iter().flatten());
            self.mirrored_waypoints.extend(m.waypoints.iter().flatten());
            self.distances.push(s.distance);
            self.held_out.push(held);
            self.drive.push(drive);
        }
        Ok(())
    }
}

/// Every row `train context` fits on, embedded: rows `0..n` as seen and `n..2n` mirrored.
struct ContextTable {
    embeddings: Tensor,
    waypoints: Tensor,
    distances: Tensor,
    /// Per row (of `n`): held out for validation, and its drive (`u32::MAX` for a single state).
    held_out: Vec<bool>,
    drive: Vec<u32>,
}

const NO_DRIVE: u32 = u32::MAX;

impl ContextTable {
    fn rows(&self) -> usize {
        self.held_out.len()
    }

    fn save(&self, path: &Path) -> Result<()> {
        let device = candle_core::Device::Cpu;
        let n = self.rows();
        let held: Vec<u8> = self.held_out.iter().map(|&h| u8::from(h)).collect();
        let tensors: std::collections::HashMap<String, Tensor> = [
            ("embeddings", self.embeddings.clone()),
            ("waypoints", self.waypoints.clone()),
            ("distances", self.distances.clone()),
            ("held_out", Tensor::from_vec(held, n, &device)?),
            ("drive", Tensor::from_vec(self.drive.clone(), n, &device)?),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let bytes = safetensors::serialize(&tensors, None)
            .with_context(|| format!("encoding the embeddings cache {}", path.display()))?;
        write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
    }

    fn load(path: &Path) -> Result<Self> {
        let mut t = candle_core::safetensors::load(path, &candle_core::Device::Cpu)?;
        let mut take = |name: &str| {
            t.remove(name)
                .ok_or_else(|| anyhow::anyhow!("{}: no {name} tensor", path.display()))
        };
        Ok(Self {
            embeddings: take("embeddings")?,
            waypoints: take("waypoints")?,
            distances: take("distances")?,
            held_out: take("held_out")?
                .to_vec1::<u8>()?
                .into_iter()
                .map(|h| h == 1)
                .collect(),
            drive: take("drive")?.to_vec1::<u32>()?,
        })
    }

    /// Embeds the drives and states `args` names with `trainer`'s (frozen) encoder.
    fn build(args: &TrainContextArgs, trainer: &Trainer, drives: &[PathBuf]) -> Result<Self> {
        let mut rng = Rng(args.seed ^ 0x00C0_47E7);
        let mut rows = ContextRows::default();
        let mut progress = Progress::new("embedding drives", drives.len());
        for (k, path) in drives.iter().enumerate() {
            let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            let steps = decode_shard(&bytes).with_context(|| format!("{}", path.display()))?;
            if !steps.is_empty() {
                let held = f64::from(rng.next_f32()) < args.validation;
                rows.add(
                    trainer,
                    &steps,
                    args.input,
                    args.context,
                    k as u32,
                    &vec![held; steps.len()],
                )?;
            }
            progress.advance("");
        }
        if let Some(dir) = &args.data {
            let mut states = load_samples(dir)?;
            shuffle(&mut states, &mut rng);
            states.truncate(args.states);
            let mut progress = Progress::new("embedding states", states.len().div_ceil(256));
            for chunk in states.chunks(256) {
                let held: Vec<bool> = chunk
                    .iter()
                    .map(|_| f64::from(rng.next_f32()) < args.validation)
                    .collect();
                rows.add(trainer, chunk, args.input, 0, NO_DRIVE, &held)?;
                progress.advance("");
            }
        }
        let n = rows.distances.len();
        ensure!(
            n > 0,
            "nothing to fit: the drives have no step and no states were given"
        );
        let device = candle_core::Device::Cpu;
        Ok(Self {
            embeddings: Tensor::cat(
                &[Tensor::cat(&rows.embeddings, 0)?, Tensor::cat(&rows.mirrored, 0)?],
                0,
            )?,
            waypoints: Tensor::from_vec(
                [rows.waypoints, rows.mirrored_waypoints].concat(),
                (2 * n, mnav_control::WAYPOINTS, 4),
                &device,
            )?,
            distances: Tensor::from_vec([rows.distances.clone(), rows.distances].concat(), 2 * n, &device)?,
            held_out: rows.held_out,
            drive: rows.drive,
        })
    }
}

/// FNV-1a over what decides a [`ContextTable`]: the weights, the inputs' names and sizes, and the
/// options that pick and embed rows; the cache file is named by it.
fn context_table_key(args: &TrainContextArgs, weights: &[u8], drives: &[PathBuf]) -> Result<u64> {
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let mut feed = |bytes: &[u8]| {
        for &b in bytes {
            hash = (hash ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    };
    feed(weights);
    let mut files = drives.to_vec();
    if let Some(dir) = &args.data {
        files.extend(shard_paths(dir)?);
    }
    for f in &files {
        let len = std::fs::metadata(f)
            .with_context(|| format!("reading {}", f.display()))?
            .len();
        feed(format!("{}:{len};", f.display()).as_bytes());
    }
    feed(
        format!(
            "{}|{}|{}|{}|{}|{}",
            args.input.name(),
            args.network,
            args.context,
            args.states,
            args.seed,
            args.validation
        )
        .as_bytes(),
    );
    Ok(hash)
}

pub fn context(args: TrainContextArgs) -> Result<()> {
    let config = network_config(&args.network)?;
    ensure!(args.batch >= 1, "--batch must be at least 1");
    ensure!(
        (0.0..=1.0).contains(&args.mirror),
        "--mirror is a probability (0 to 1), got {}",
        args.mirror
    );
    let bytes =
        std::fs::read(&args.weights).with_context(|| format!("reading {}", args.weights.display()))?;
    let adam = AdamConfig {
        learning_rate: args.learning_rate,
        ..AdamConfig::default()
    };
    let mut trainer = Trainer::from_weights(&config, adam, &bytes)
        .with_context(|| format!("{}", args.weights.display()))?;
    let clock = Instant::now();
    let drives = shard_paths(&args.drives)?;
    // The embeddings take most of the time and depend only on the inputs: kept beside the output
    // and reused by a later run with other training settings.
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let cache = args.out.join(format!(
        "embeddings-{:016x}.safetensors",
        context_table_key(&args, &bytes, &drives)?
    ));
    let table = match cache.exists().then(|| ContextTable::load(&cache)) {
        Some(Ok(table)) => table,
        other => {
            if let Some(Err(e)) = other {
                tracing::warn!("{}: {e:#}; embedding again", cache.display());
            }
            let table = ContextTable::build(&args, &trainer, &drives)?;
            table.save(&cache)?;
            table
        }
    };
    let n = table.rows();
    let drive_rows = table.drive.iter().filter(|&&d| d != NO_DRIVE).count();
    let drive_count = {
        let mut ids: Vec<u32> = table.drive.iter().copied().filter(|&d| d != NO_DRIVE).collect();
        ids.dedup();
        ids.len()
    };
    let mut rng = Rng(args.seed ^ 0x005E_EDC7);
    let device = candle_core::Device::Cpu;
    let (validation, training): (Vec<u32>, Vec<u32>) =
        (0..n as u32).partition(|&i| table.held_out[i as usize]);
    ensure!(!training.is_empty(), "every row is held out; lower --validation");
    // Training rows grouped by drive, for --steps-per-drive.
    let mut by_drive: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
    for &i in &training {
        by_drive.entry(table.drive[i as usize]).or_default().push(i);
    }
    let epoch_rows = |rng: &mut Rng| -> Vec<u32> {
        let mut rows = Vec::with_capacity(training.len());
        for (&drive, members) in &by_drive {
            match args.steps_per_drive {
                Some(cap) if drive != NO_DRIVE && members.len() > cap => {
                    let mut m = members.clone();
                    shuffle(&mut m, rng);
                    rows.extend_from_slice(&m[..cap]);
                }
                _ => rows.extend_from_slice(members),
            }
        }
        shuffle(&mut rows, rng);
        rows
    };
    let select = |indices: &[u32]| -> Result<(Tensor, Tensor, Tensor)> {
        let idx = Tensor::from_vec(indices.to_vec(), indices.len(), &device)?;
        Ok((
            table.embeddings.index_select(&idx, 0)?,
            table.waypoints.index_select(&idx, 0)?,
            table.distances.index_select(&idx, 0)?,
        ))
    };
    let held = if validation.is_empty() {
        None
    } else {
        Some(select(&validation)?)
    };
    let mut meta = BTreeMap::new();
    meta.insert(CONTEXT_METADATA.to_string(), args.context.to_string());
    let weights_path = args.out.join("weights.safetensors");
    let mut history: Vec<(usize, f32, Option<f32>)> = Vec::new();
    let per_epoch = epoch_rows(&mut Rng(args.seed)).len();
    let batches = per_epoch.div_ceil(args.batch);
    let mut progress = Progress::new("train context", batches * args.epochs);
    for epoch in 0..args.epochs {
        let order = epoch_rows(&mut rng);
        let mut sum = 0f64;
        for (b, chunk) in order.chunks(args.batch).enumerate() {
            let picked: Vec<u32> = chunk
                .iter()
                .map(|&i| {
                    if rng.next_f32() < args.mirror {
                        i + n as u32
                    } else {
                        i
                    }
                })
                .collect();
            let (e, y, d) = select(&picked)?;
            sum += f64::from(trainer.heads_step(&e, &y, &d)?);
            progress.advance(&format!("epoch {} loss {:.4}", epoch + 1, sum / (b + 1) as f64));
        }
        let train_loss = (sum / batches as f64) as f32;
        let validation_loss = match &held {
            Some((e, y, d)) => Some(trainer.evaluate_heads(e, y, d)?),
            None => None,
        };
        let score = |h: &(usize, f32, Option<f32>)| h.2.unwrap_or(h.1);
        let best_so_far = history.iter().map(score).fold(f32::INFINITY, f32::min);
        history.push((epoch + 1, train_loss, validation_loss));
        if score(&(epoch + 1, train_loss, validation_loss)) < best_so_far {
            write_atomic(&weights_path, &trainer.weights_bytes_with(Some(meta.clone()))?)
                .with_context(|| format!("writing {}", weights_path.display()))?;
        }
        write_loss_files(&args.out, &history)?;
    }
    let best = history
        .iter()
        .min_by(|a, b| a.2.unwrap_or(a.1).total_cmp(&b.2.unwrap_or(b.1)))
        .copied();
    let report = json!({
        "out": args.out,
        "input": args.input.name(),
        "network": args.network,
        "context": args.context,
        "drives": drive_count,
        "drive_steps": drive_rows,
        "states": n - drive_rows,
        "training_rows": per_epoch,
        "validation_rows": validation.len(),
        "epochs": args.epochs,
        "best_epoch": best.map(|h| h.0),
        "first_validation_loss": history.first().and_then(|h| h.2),
        "validation_loss": best.and_then(|h| h.2),
        "seconds": clock.elapsed().as_secs_f64(),
    });
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "{}: heads fitted to {}-view context on {} drive steps and {} states, best validation {} -> {}",
            args.input.name(),
            args.context + 1,
            drive_rows,
            n - drive_rows,
            best.and_then(|h| h.2)
                .map_or("-".to_string(), |v| format!("{v:.4}")),
            weights_path.display()
        );
        Ok(())
    }
}

/// `loss.csv` and a `loss.png` curve (training blue, validation orange, log scale).
fn write_loss_files(out: &Path, history: &[(usize, f32, Option<f32>)]) -> Result<()> {
    let mut csv = String::from("epoch,train_loss,validation_loss\n");
    for (e, t, v) in history {
        csv.push_str(&format!(
            "{e},{t},{}\n",
            v.map_or(String::new(), |v| v.to_string())
        ));
    }
    write_atomic(&out.join("loss.csv"), csv.as_bytes())?;
    let (w, h, margin) = (640u32, 360u32, 30u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let values: Vec<f32> = history
        .iter()
        .flat_map(|(_, t, v)| std::iter::once(*t).chain(*v))
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if values.is_empty() {
        return save_png(out, &img);
    }
    let (lo, hi) = values
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v.ln()), b.max(v.ln()))
        });
    let span = (hi - lo).max(1e-6);
    let n = history.len().max(2) - 1;
    let to_px = |i: usize, v: f32| -> (i64, i64) {
        let x = margin as f32 + (w - 2 * margin) as f32 * i as f32 / n as f32;
        let y = (h - margin) as f32 - (h - 2 * margin) as f32 * (v.ln() - lo) / span;
        (x as i64, y as i64)
    };
    // Axes.
    for x in margin..w - margin {
        img.put_pixel(x, h - margin, image::Rgb([0, 0, 0]));
    }
    for y in margin..=h - margin {
        img.put_pixel(margin, y, image::Rgb([0, 0, 0]));
    }
    let mut draw = |points: Vec<(i64, i64)>, colour: [u8; 3]| {
        for pair in points.windows(2) {
            let ((x0, y0), (x1, y1)) = (pair[0], pair[1]);
            let steps = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
            for s in 0..=steps {
                let x = x0 + (x1 - x0) * s / steps;
                let y = y0 + (y1 - y0) * s / steps;
                for (dx, dy) in [(0, 0), (0, 1), (1, 0)] {
                    let (px, py) = (x + dx, y + dy);
                    if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                        img.put_pixel(px as u32, py as u32, image::Rgb(colour));
                    }
                }
            }
        }
    };
    let train: Vec<(i64, i64)> = history
        .iter()
        .enumerate()
        .map(|(i, (_, t, _))| to_px(i, *t))
        .collect();
    draw(train, [31, 119, 180]);
    let val: Vec<(i64, i64)> = history
        .iter()
        .enumerate()
        .filter_map(|(i, (_, _, v))| v.map(|v| to_px(i, v)))
        .collect();
    draw(val, [255, 127, 14]);
    save_png(out, &img)
}

fn save_png(out: &Path, img: &image::RgbImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)?;
    write_atomic(&out.join("loss.png"), &bytes)?;
    Ok(())
}
