//! The command line: its top level and the dispatch to each command family's module.

use anyhow::Result;
use clap::{Parser, Subcommand};

/// Visual navigation on a pixel-relative 3D map (MASt3R-Nav).
#[derive(Debug, Parser)]
#[command(name = "mast3r-nav", version, about, long_about = None, arg_required_else_help = false)]
struct Cli {
    /// Log filter (tracing `EnvFilter` syntax), e.g. `info` or `mnav_core=debug`.
    #[arg(long, global = true, env = "MNAV_LOG", default_value = "warn")]
    log: String,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The navigation server and dashboard (the default with no arguments: simulated robot).
    Serve(mnav_server::ServeArgs),
    /// Build, plan on and cost queries against pixel-relative maps.
    #[command(subcommand)]
    Map(crate::map::MapCommand),
    /// MASt3R on two images: pointmaps and matches as a two-frame teach bundle.
    Match(crate::matching::MatchArgs),
    /// The built-in simulator: teach bundles from procedural houses.
    #[command(subcommand)]
    Sim(crate::sim::SimCommand),
    /// The simulator as a robot process on the standard ROS 2 topics over zenoh.
    SimRobot(crate::robot::SimRobotArgs),
    /// Inspect and drive any robot on the zenoh network (simulated or real).
    #[command(subcommand)]
    Robot(crate::robot::RobotCommand),
    /// Every controller on the same held-out episodes: the paper's Table I (SPL, Soft-SPL per task).
    Eval(crate::eval::EvalArgs),
    /// PixelReact training: samples from procedural houses, then fitting the network.
    #[command(subcommand)]
    Train(crate::train::TrainCommand),
    /// Benchmarks (release builds only give real numbers).
    #[command(subcommand)]
    Bench(crate::bench::BenchCommand),
}

/// The whole program: parses the command line, sets up logging, runs the command.
pub fn main_entry() -> std::process::ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    // A mistyped MNAV_SIMD would silently run the widest path: refuse it before any work.
    let requested = mnav_core::simd::SimdPath::requested().map_err(anyhow::Error::msg)?;
    let path = mnav_core::simd::SimdPath::current();
    if let Some(cap) = requested
        && cap > path
    {
        tracing::warn!(
            "{}={}: this CPU runs at most {}",
            mnav_core::simd::SIMD_VARIABLE,
            cap.name(),
            path.name()
        );
    }
    match cli.command {
        None => mnav_server::serve(mnav_server::ServeArgs::defaults()),
        Some(Command::Serve(a)) => mnav_server::serve(a),
        Some(Command::Map(c)) => crate::map::run(c),
        Some(Command::Match(a)) => crate::matching::run(a),
        Some(Command::Sim(c)) => crate::sim::run(c),
        Some(Command::SimRobot(a)) => crate::robot::sim_robot(a),
        Some(Command::Robot(c)) => crate::robot::run(c),
        Some(Command::Eval(a)) => crate::eval::eval(a),
        Some(Command::Train(c)) => crate::train::run(c),
        Some(Command::Bench(c)) => crate::bench::run(c),
    }
}
