//! `mast3r-nav train data` (training samples from procedural houses) and `mast3r-nav train fit`
//! (Adam on those samples, checkpoints, a loss curve).

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use clap::Args;
use mnav_control::dataset::NO_OBJECT;
use mnav_control::{
    AdamConfig, CostInput, PixelReactConfig, Sample, Trainer, decode_shard, encode_shard, wayobject_goalness,
    waypixel_goalness,
};
use mnav_core::atomic_write::write_atomic;
use mnav_sim::SceneSource;
use mnav_sim::episode::{Task, run_episode, setup_episode};
use mnav_sim::navigation::{NavigationMap, object_costs, path_length, point_along, waypoint_labels};
use mnav_sim::oracle::{NoiseModel, NoisePreset};
use mnav_sim::render::{Frame, Pose2, Renderer};
use mnav_sim::robot::wrap_angle;
use mnav_sim::route::robot_geodesics;
use mnav_sim::teach::TeachConfig;
use serde_json::json;

use crate::controllers::LearntController;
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
}

/// The samples of one procedural house.
fn scene_samples(seed: u64, args: &TrainDataArgs, policy: Option<&Policy>) -> Result<(Vec<Sample>, usize)> {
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
    let robot = config.robot;
    let geodesics = robot_geodesics(&scene, &robot);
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
                // Driven as `eval` drives it, stall recovery included, so the states are the ones
                // the evaluated controller meets.
                let controller =
                    LearntController::new("policy", &scene, &nav, &p.weights, &p.network, p.input)?;
                let mut controller = crate::controllers::with_recovery(Box::new(controller), false);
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
            let objects = object_costs(&frame, &view.costmap);
            let (h, w) = (frame.height as usize, frame.width as usize);
            samples.push(Sample {
                waypixel: waypixel_goalness(&view.costmap),
                wayobject: wayobject_goalness(&frame.instance, (h, w), &objects, NO_OBJECT),
                waypoints,
                distance,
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
        }),
        None => None,
    };
    let clock = Instant::now();
    let mut progress = Progress::new("train data", args.scenes as usize);
    let (mut written, mut kept, mut samples_total, mut skipped_total) = (0usize, 0usize, 0usize, 0usize);
    for seed in args.first_seed..=last {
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
    let mut samples = Vec::new();
    for p in &paths {
        let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
        samples.extend(decode_shard(&bytes).with_context(|| format!("{}", p.display()))?);
    }
    Ok(samples)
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
