//! `mast3r-nav train …`: PixelReact training, one module per job — `data` (samples from
//! procedural houses), `fit` (Adam on them, checkpoints, a loss curve), `context` (the heads fitted
//! to the mean embedding of earlier views), `average` (the mean of weights files). What the jobs
//! share is here: the seeded generator, the progress line, the shard files and the loss curve.

mod average;
mod context;
mod data;
mod fit;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use clap::Subcommand;
use mnav_control::{Sample, decode_shard};
use mnav_core::atomic_write::write_atomic;
use mnav_core::rng::SplitMix64;

#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// Training samples (WayPixel and WayObject costmaps, shortest-path waypoints) from procedural houses.
    Data(data::TrainDataArgs),
    /// Fit the controller (Adam, L2 loss) on samples from `train data`; checkpoints and a loss curve.
    Fit(fit::TrainFitArgs),
    /// Fit a trained controller's heads to the mean embedding of the current and earlier views
    /// (the published goal_uses_context) on drives from `train data --drives`.
    Context(context::TrainContextArgs),
    /// The element-wise mean of weights files of one network (say two fine-tuning runs from the
    /// same checkpoint); how the shipped files were made.
    Average(average::TrainAverageArgs),
}

/// Runs a `train` command.
pub fn run(command: TrainCommand) -> Result<()> {
    match command {
        TrainCommand::Data(a) => data::data(a),
        TrainCommand::Fit(a) => fit::fit(a),
        TrainCommand::Context(a) => context::context(a),
        TrainCommand::Average(a) => average::average(a),
    }
}

/// Procedural seeds at or above this are held out for evaluation.
pub const FIRST_EVALUATION_SEED: u64 = 10_000;

/// The workspace's seeded generator, drawn the way the training jobs draw.
pub(crate) struct Rng(SplitMix64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }

    /// Uniform in `[0, 1)`.
    pub(crate) fn next_f32(&mut self) -> f32 {
        self.0.unit()
    }

    /// Uniform in `[-a, a]`.
    pub(crate) fn symmetric(&mut self, a: f32) -> f32 {
        (2.0 * self.next_f32() - 1.0) * a
    }

    pub(crate) fn below(&mut self, n: usize) -> usize {
        ((self.next_f32() * n as f32) as usize).min(n.saturating_sub(1))
    }
}

/// A progress line on stderr, redrawn in place on a terminal, every 10% otherwise.
pub(crate) struct Progress {
    label: &'static str,
    total: usize,
    done: usize,
    start: Instant,
    tty: bool,
    last_decile: usize,
}

impl Progress {
    pub(crate) fn new(label: &'static str, total: usize) -> Self {
        Self {
            label,
            total: total.max(1),
            done: 0,
            start: Instant::now(),
            tty: std::io::stderr().is_terminal(),
            last_decile: 0,
        }
    }

    pub(crate) fn advance(&mut self, note: &str) {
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

/// Every sample of every shard in `dir`, in file-name order.
pub(crate) fn load_samples(dir: &Path) -> Result<Vec<Sample>> {
    let mut samples = Vec::new();
    for p in &shard_paths(dir)? {
        let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
        samples.extend(decode_shard(&bytes).with_context(|| format!("{}", p.display()))?);
    }
    Ok(samples)
}

/// The `.mnds` shards in `dir`, in file-name order (at least one).
pub(crate) fn shard_paths(dir: &Path) -> Result<Vec<PathBuf>> {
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
pub(crate) fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        items.swap(i, rng.below(i + 1));
    }
}

/// `loss.csv` and a `loss.png` curve (training blue, validation orange, log scale).
pub(crate) fn write_loss_files(out: &Path, history: &[(usize, f32, Option<f32>)]) -> Result<()> {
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

pub(crate) fn save_png(out: &Path, img: &image::RgbImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)?;
    write_atomic(&out.join("loss.png"), &bytes)?;
    Ok(())
}
