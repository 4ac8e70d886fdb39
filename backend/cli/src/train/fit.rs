//! `mast3r-nav train fit`: Adam (L2 loss) on the samples of `train data`; checkpoints and a loss
//! curve.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use clap::Args;
use mnav_control::{AdamConfig, Sample, Trainer};
use mnav_core::atomic_write::write_atomic;
use serde_json::json;

use super::{Progress, Rng, load_samples, shuffle, write_loss_files};
use crate::args::{NetworkArgs, SplitArgs};
use crate::output::print_json_line;

#[derive(Debug, Args)]
pub struct TrainFitArgs {
    /// Folder of shards from `train data`.
    #[arg(long)]
    data: PathBuf,
    /// Folder for checkpoint.safetensors (the last epoch, for --resume), best.safetensors (the epoch
    /// with the least validation loss), weights.safetensors (= best at the end), loss.csv, loss.png.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    net: NetworkArgs,
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 7e-4)]
    learning_rate: f64,
    #[command(flatten)]
    split: SplitArgs,
    /// Start from these weights (say the shipped ones) with fresh Adam moments: fine-tuning on
    /// new data. A checkpoint found by --resume takes precedence.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Continue from OUT/checkpoint.safetensors if it exists.
    #[arg(long)]
    resume: bool,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

pub fn fit(args: TrainFitArgs) -> Result<()> {
    let config = args.net.network.config();
    ensure!(
        args.batch >= 2,
        "--batch must be at least 2 (batch norm needs statistics)"
    );
    ensure!(
        (0.0..=1.0).contains(&args.split.mirror),
        "--mirror is a probability (0 to 1), got {}",
        args.split.mirror
    );
    let samples = load_samples(&args.data)?;
    let mut order: Vec<usize> = (0..samples.len()).collect();
    let mut rng = Rng::new(args.split.seed ^ 0x7E57);
    shuffle(&mut order, &mut rng);
    let held = ((samples.len() as f64 * args.split.validation.clamp(0.0, 0.5)) as usize).min(samples.len());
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
    let mut trainer = match &args.init {
        Some(path) => {
            let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            Trainer::from_weights(&config, adam, &bytes).with_context(|| format!("{}", path.display()))?
        }
        None => Trainer::new(&config, adam, args.split.seed)?,
    };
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
        let mut epoch_rng = Rng::new(args.split.seed ^ (epoch as u64 + 1).wrapping_mul(0x9E37));
        shuffle(&mut epoch_order, &mut epoch_rng);
        let mut mirror_rng = Rng::new(args.split.seed ^ (epoch as u64 + 1).wrapping_mul(0xA24B_AED4));
        let mut sum = 0f64;
        for (b, chunk) in epoch_order.chunks_exact(args.batch).enumerate() {
            let mirrored: Vec<Option<Sample>> = chunk
                .iter()
                .map(|&i| (mirror_rng.next_f32() < args.split.mirror).then(|| samples[i].mirrored()))
                .collect();
            let batch: Vec<&Sample> = chunk
                .iter()
                .zip(&mirrored)
                .map(|(&i, m)| m.as_ref().unwrap_or(&samples[i]))
                .collect();
            let loss = trainer.train_step(&batch, args.net.input)?;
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
                total += f64::from(trainer.evaluate(&batch, args.net.input)?) * batch.len() as f64;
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
        meta.insert("input".to_string(), args.net.input.name().to_string());
        meta.insert("network".to_string(), args.net.network.name().to_string());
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
        "input": args.net.input.name(),
        "network": args.net.network.name(),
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
            args.net.input.name(),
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
