//! `mast3r-nav train average`: the element-wise mean of weights files of one network.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, ensure};
use clap::Args;
use mnav_control::{CONTEXT_METADATA, average_weights, load_network, weights_context};
use mnav_core::atomic_write::write_atomic;
use mnav_nav::NetworkSize;
use serde_json::json;

use crate::output::print_json_line;

#[derive(Debug, Args)]
pub struct TrainAverageArgs {
    /// Weights files (from `train fit` or `train context`) of one network size, two or more.
    #[arg(required = true, num_args = 2..)]
    weights: Vec<PathBuf>,
    /// Where the mean is written (atomically).
    #[arg(long)]
    out: PathBuf,
    /// Network size the files are for: small or published (the mean is checked to load into it).
    #[arg(long, value_enum, default_value_t = NetworkSize::Small)]
    network: NetworkSize,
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
    let network = args.network.config();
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
