//! `mast3r-nav`: the MASt3R-Nav server (`serve`, the default) and command line (map pipeline,
//! simulator, training, benchmarks).
//!
//! The binary is [`main_entry`]; the library exists so that end-to-end tests can run the server
//! in-process: [`server::App`] (store, robot, control, recorder, jobs, navigator) and
//! [`server::serve_on`] serve [`server::api::router`] on any listener.
//!
//! ```no_run
//! # async fn run() -> anyhow::Result<()> {
//! use mast3r_nav::server::{App, ServeArgs, serve_on};
//! let args = ServeArgs::parse_from(["mast3r-nav", "--port", "0", "--zenoh-port", "0"])?;
//! let app = App::open(&args)?;
//! app.spawn_tasks();
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
//! serve_on(app, listener, std::future::pending()).await
//! # }
//! ```

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use mnav_core::IntraStrategy;

mod bench;
mod bench_gpu;
mod bench_link;
mod controllers;
mod eval_cmd;
mod map_cmd;
mod match_cmd;
mod output;
mod robot_cmd;
pub mod server;
mod shipped;
mod sim_cmd;
mod train_cmd;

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
    Serve(server::ServeArgs),
    /// Build, plan on and cost queries against pixel-relative maps.
    #[command(subcommand)]
    Map(MapCommand),
    /// MASt3R on two images: pointmaps and matches as a two-frame teach bundle.
    Match(match_cmd::MatchArgs),
    /// The built-in simulator: teach bundles from procedural houses.
    #[command(subcommand)]
    Sim(SimCommand),
    /// The simulator as a robot process on the standard ROS 2 topics over zenoh.
    SimRobot(robot_cmd::SimRobotArgs),
    /// Inspect and drive any robot on the zenoh network (simulated or real).
    #[command(subcommand)]
    Robot(RobotCommand),
    /// Every controller on the same held-out episodes: the paper's Table I (SPL, Soft-SPL per task).
    Eval(eval_cmd::EvalArgs),
    /// PixelReact training: samples from procedural houses, then fitting the network.
    #[command(subcommand)]
    Train(TrainCommand),
    /// Benchmarks (release builds only give real numbers).
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
enum RobotCommand {
    /// The topics and ROS nodes seen on the network (like `ros2 topic list`).
    List(robot_cmd::RobotListArgs),
    /// Print a topic's messages (like `ros2 topic echo`).
    Echo(robot_cmd::RobotEchoArgs),
    /// Send velocity commands: fixed ones for a while, or from the keyboard.
    Drive(robot_cmd::RobotDriveArgs),
}

#[derive(Debug, Subcommand)]
enum MapCommand {
    /// Build a map from a teach bundle (see FORMATS.md) and write the map file.
    Build(BuildArgs),
    /// Cost to the goal for every node; optionally every frame's dense costmap.
    Plan(PlanArgs),
    /// The dense WayPixel costmap of a query image (Eqs. 3-5).
    Costmap(CostmapArgs),
    /// Print what a map file holds.
    Inspect(InspectArgs),
}

#[derive(Debug, Args)]
struct BuildArgs {
    /// Teach bundle folder (meta.json, pointmaps/, matches/, ...).
    bundle: PathBuf,
    /// Map file to write.
    #[arg(long)]
    out: PathBuf,
    /// Intra-frame connectivity: emst, delaunay or exhaustive.
    #[arg(long, default_value = "emst")]
    intra: IntraStrategy,
    /// Keep every N-th correspondence of each pair.
    #[arg(long, default_value_t = 10)]
    subsample: usize,
    /// Merge nodes joined by zero-cost correspondences.
    #[arg(long)]
    merge: bool,
    /// Drop correspondences whose pixels have a confidence below this (needs conf/ in the bundle).
    #[arg(long)]
    min_confidence: Option<f32>,
    /// Drop the matches that disagree with the similarity transform between their two frames'
    /// pointmaps first (RANSAC; what the navigation server does).
    #[arg(long)]
    verify: bool,
    /// Print one JSON line with counts and stage timings as the last line.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct PlanArgs {
    /// Map file.
    map: PathBuf,
    /// Goal file {"frame": t, "pixels": [[x, y], ...]}; default: the bundle's goal.json.
    #[arg(long)]
    goal: Option<PathBuf>,
    /// Teach bundle the map was built from; default: the path recorded in the map.
    #[arg(long)]
    bundle: Option<PathBuf>,
    /// Write node costs as float32 (nodes,) .npy.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write every frame's dense costmap as float32 (H, W) .npy files into this folder.
    #[arg(long)]
    frame_costmaps: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct CostmapArgs {
    /// Map file.
    map: PathBuf,
    /// Query folder (query/pointmap.npy, query/matches/RRRRRR.npy), or the folder that holds query/.
    #[arg(long)]
    query: PathBuf,
    /// Output costmap, float32 (H, W) .npy (metres; inf where unreachable or invalid).
    #[arg(long)]
    out: PathBuf,
    /// Goal file; default: the bundle's goal.json.
    #[arg(long)]
    goal: Option<PathBuf>,
    /// Teach bundle the map was built from; default: the path recorded in the map.
    #[arg(long)]
    bundle: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct InspectArgs {
    map: PathBuf,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Drive a teach route through a scene and write it as a teach bundle (FORMATS.md).
    Bundle(sim_cmd::SimBundleArgs),
    /// Run one episode headless: summary.json (success, SPL, ...) and topdown.png.
    Episode(sim_cmd::SimEpisodeArgs),
}

#[derive(Debug, Subcommand)]
enum TrainCommand {
    /// Training samples (WayPixel and WayObject costmaps, shortest-path waypoints) from procedural houses.
    Data(train_cmd::TrainDataArgs),
    /// Fit the controller (Adam, L2 loss) on samples from `train data`; checkpoints and a loss curve.
    Fit(train_cmd::TrainFitArgs),
    /// Fit a trained controller's heads to the mean embedding of the current and earlier views
    /// (the published goal_uses_context) on drives from `train data --drives`.
    Context(train_cmd::TrainContextArgs),
    /// The element-wise mean of weights files of one network (say two fine-tuning runs from the
    /// same checkpoint); how the shipped files were made.
    Average(train_cmd::TrainAverageArgs),
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Map build, Dijkstra, dense costmaps and map size at the paper's scales (Tables II and III).
    Map(bench::BenchMapArgs),
    /// Simulator rendering speed and geodesic queries.
    Sim(bench::BenchSimArgs),
    /// A full-size MASt3R forward pass (random weights in the released shapes).
    Mast3r(bench::BenchMast3rArgs),
    /// Camera frames across processes over zenoh: latency and drops.
    Link(bench_link::BenchLinkArgs),
    /// The navigation loop per camera frame (frame → cmd_vel) with the oracle matcher.
    Nav(bench::BenchNavArgs),
    /// GPU kernels (wgpu) beside the CPU code per stage: dense costmap, bridging costs, reciprocal NN.
    Gpu(bench_gpu::BenchGpuArgs),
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
    match cli.command {
        None => server::serve(server::ServeArgs::defaults()),
        Some(Command::Serve(a)) => server::serve(a),
        Some(Command::Map(MapCommand::Build(a))) => map_cmd::build(a),
        Some(Command::Map(MapCommand::Plan(a))) => map_cmd::plan(a),
        Some(Command::Map(MapCommand::Costmap(a))) => map_cmd::costmap(a),
        Some(Command::Map(MapCommand::Inspect(a))) => map_cmd::inspect(a),
        Some(Command::Match(a)) => match_cmd::run(a),
        Some(Command::Sim(SimCommand::Bundle(a))) => sim_cmd::bundle(a),
        Some(Command::Sim(SimCommand::Episode(a))) => sim_cmd::episode(a),
        Some(Command::Eval(a)) => eval_cmd::eval(a),
        Some(Command::Train(TrainCommand::Data(a))) => train_cmd::data(a),
        Some(Command::Train(TrainCommand::Fit(a))) => train_cmd::fit(a),
        Some(Command::Train(TrainCommand::Context(a))) => train_cmd::context(a),
        Some(Command::Train(TrainCommand::Average(a))) => train_cmd::average(a),
        Some(Command::Bench(BenchCommand::Map(a))) => bench::map(a),
        Some(Command::Bench(BenchCommand::Sim(a))) => bench::sim(a),
        Some(Command::Bench(BenchCommand::Mast3r(a))) => bench::mast3r(a),
        Some(Command::Bench(BenchCommand::Link(a))) => bench_link::link(a),
        Some(Command::Bench(BenchCommand::Nav(a))) => bench::nav(a),
        Some(Command::Bench(BenchCommand::Gpu(a))) => bench_gpu::gpu(a),
        Some(Command::SimRobot(a)) => robot_cmd::sim_robot(a),
        Some(Command::Robot(RobotCommand::List(a))) => robot_cmd::list(a),
        Some(Command::Robot(RobotCommand::Echo(a))) => robot_cmd::echo(a),
        Some(Command::Robot(RobotCommand::Drive(a))) => robot_cmd::drive(a),
    }
}
