//! `mast3r-nav train context`: a trained controller's heads fitted to the mean embedding of the
//! current and earlier views (the published `goal_uses_context`) on drives from
//! `train data --drives`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use candle_core::Tensor;
use clap::Args;
use mnav_control::{AdamConfig, CONTEXT_METADATA, CostInput, Sample, Trainer, context_means, decode_shard};
use mnav_core::atomic_write::write_atomic;
use serde_json::json;

use super::{Progress, Rng, load_samples, shard_paths, shuffle, write_loss_files};
use crate::args::{NetworkArgs, SplitArgs};
use crate::output::print_json_line;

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
    #[command(flatten)]
    net: NetworkArgs,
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
    #[command(flatten)]
    split: SplitArgs,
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
            self.waypoints
                .extend(s.waypoints.iter().flat_map(|w| w.to_array()));
            self.mirrored_waypoints
                .extend(m.waypoints.iter().flat_map(|w| w.to_array()));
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
        let mut rng = Rng::new(args.split.seed ^ 0x00C0_47E7);
        let mut rows = ContextRows::default();
        let mut progress = Progress::new("embedding drives", drives.len());
        for (k, path) in drives.iter().enumerate() {
            let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            let steps = decode_shard(&bytes).with_context(|| format!("{}", path.display()))?;
            if !steps.is_empty() {
                let held = f64::from(rng.next_f32()) < args.split.validation;
                rows.add(
                    trainer,
                    &steps,
                    args.net.input,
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
                    .map(|_| f64::from(rng.next_f32()) < args.split.validation)
                    .collect();
                rows.add(trainer, chunk, args.net.input, 0, NO_DRIVE, &held)?;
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
            args.net.input.name(),
            args.net.network,
            args.context,
            args.states,
            args.split.seed,
            args.split.validation
        )
        .as_bytes(),
    );
    Ok(hash)
}

pub fn context(args: TrainContextArgs) -> Result<()> {
    let config = args.net.network.config();
    ensure!(args.batch >= 1, "--batch must be at least 1");
    ensure!(
        (0.0..=1.0).contains(&args.split.mirror),
        "--mirror is a probability (0 to 1), got {}",
        args.split.mirror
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
    let mut rng = Rng::new(args.split.seed ^ 0x005E_EDC7);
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
    let per_epoch = epoch_rows(&mut Rng::new(args.split.seed)).len();
    let batches = per_epoch.div_ceil(args.batch);
    let mut progress = Progress::new("train context", batches * args.epochs);
    for epoch in 0..args.epochs {
        let order = epoch_rows(&mut rng);
        let mut sum = 0f64;
        for (b, chunk) in order.chunks(args.batch).enumerate() {
            let picked: Vec<u32> = chunk
                .iter()
                .map(|&i| {
                    if rng.next_f32() < args.split.mirror {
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
        "input": args.net.input.name(),
        "network": args.net.network.name(),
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
            args.net.input.name(),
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
