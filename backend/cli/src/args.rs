//! Argument groups more than one command shares, flattened into each (`#[command(flatten)]`).

use anyhow::{Result, ensure};
use mnav_control::CostInput;
use mnav_nav::{MethodOptions, NetworkSize};
use mnav_sim::episode::Task;
use mnav_sim::oracle::NoisePreset;
use mnav_sim::render::CameraSpec;
use mnav_sim::teach::LoopClosure;

/// How a method drives (`eval`, `sim episode`).
#[derive(Debug, Clone, clap::Args)]
pub struct DriveArgs {
    /// Network size of the learnt methods' weights.
    #[arg(long, value_enum, default_value_t = NetworkSize::Small)]
    pub network: NetworkSize,
    /// Drive without the stall recovery (backing out when odometry shows the robot pushing against
    /// something) that every method but the expert otherwise gets.
    #[arg(long)]
    pub no_recovery: bool,
    /// Earlier views whose network embeddings the learnt methods average with the current one (the
    /// published `goal_uses_context` uses 5; 0 reads the current view alone); default: what each
    /// weights file was trained for.
    #[arg(long)]
    pub context: Option<usize>,
}

impl DriveArgs {
    /// The controller options, with a learnt method's `weights` (default: the shipped ones).
    pub fn options(&self, weights: Option<std::sync::Arc<[u8]>>) -> MethodOptions {
        MethodOptions {
            network: self.network,
            weights,
            context: self.context,
            recovery: !self.no_recovery,
            ..MethodOptions::default()
        }
    }
}

/// How episode maps are built and localised against (`eval` and `sim episode`).
#[derive(Debug, Clone, clap::Args)]
pub struct MapOptions {
    /// Map frames nearest the robot that each view is matched with (the published oracle uses 8).
    #[arg(
        long,
        default_value_t = mnav_sim::navigation::CANDIDATE_FRAMES,
        value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..)
    )]
    pub submap: usize,
    /// Build the maps from the window of following keyframes only, as published (no loop closure).
    #[arg(long)]
    pub no_loop_closure: bool,
    /// Keep every match the matcher reports, as published (no geometric verification of the map's
    /// and the views' matches).
    #[arg(long)]
    pub no_verify: bool,
    /// What builds the maps and localises the views: the simulator's oracle (true geometry, the
    /// map frames nearest the true pose) or the RGB-D matcher on the rendered colour and depth (a
    /// tracked window of 8 map frames; --submap is the oracle's).
    #[arg(long, value_enum, default_value = "oracle")]
    pub matcher: mnav_nav::rgbd::EpisodeMatcher,
}

impl MapOptions {
    /// Whether matches are verified ([`mnav_sim::teach::TeachConfig::verify`]).
    pub fn verify(&self) -> bool {
        !self.no_verify
    }

    pub fn loop_closure(&self) -> LoopClosure {
        if self.no_loop_closure {
            LoopClosure::OFF
        } else {
            LoopClosure::default()
        }
    }
}

/// The simulated camera (`sim bundle`, `sim-robot`).
#[derive(Debug, Clone, clap::Args)]
pub struct CameraArgs {
    /// Image width (pixels).
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    /// Image height (pixels).
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    /// Horizontal field of view (degrees).
    #[arg(long, default_value_t = 120.0)]
    pub hfov: f32,
    /// Camera height above the floor (metres; the published protocol teaches at 1.31 m).
    #[arg(long, visible_alias = "teach-height", default_value_t = 0.4)]
    pub mount_height: f32,
}

impl CameraArgs {
    pub fn spec(&self) -> Result<CameraSpec> {
        ensure!(
            self.width > 0 && self.height > 0,
            "--width and --height must be positive"
        );
        ensure!(
            self.hfov.is_finite() && self.hfov > 0.0 && self.hfov < 180.0,
            "--hfov {} is not a field of view between 0 and 180 degrees",
            self.hfov
        );
        Ok(CameraSpec {
            width: self.width,
            height: self.height,
            hfov_degrees: self.hfov,
            mount_height: self.mount_height,
        })
    }
}

/// Which episodes: the tasks and the oracle matcher's noise (`eval`, `train data`).
#[derive(Debug, Clone, clap::Args)]
pub struct EpisodeArgs {
    /// Tasks whose teach routes and goals are used (comma separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "imitate,alt-goal,shortcut,reverse"
    )]
    pub tasks: Vec<Task>,
    /// Oracle matcher noise: none or mast3r-like.
    #[arg(long, default_value = "mast3r-like")]
    pub noise: NoisePreset,
}

/// The network a training run fits (`train fit`, `train context`).
#[derive(Debug, Clone, clap::Args)]
pub struct NetworkArgs {
    /// Costmap the controller reads: waypixel (PixelReact) or wayobject (ObjectReact).
    #[arg(long, default_value = "waypixel")]
    pub input: CostInput,
    /// Network size: small (for CPU training) or published.
    #[arg(long, value_enum, default_value_t = NetworkSize::Small)]
    pub network: NetworkSize,
}

/// How a training run draws its data (`train fit`, `train context`).
#[derive(Debug, Clone, clap::Args)]
pub struct SplitArgs {
    /// Seed of the initialisation, the shuffles, the mirror choices and the validation split.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fraction of samples (of drives, for `train context`) held out for the validation loss.
    #[arg(long, default_value_t = 0.05)]
    pub validation: f64,
    /// Probability that a training sample is used as its mirror image (left and right swapped, see
    /// `Sample::mirrored`) in an epoch; 0 disables the augmentation.
    #[arg(long, default_value_t = 0.5)]
    pub mirror: f32,
}

/// How `sim export` (and `eval --as-mesh`) write a procedural house as a mesh.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// Stand the house on a plinth on a slab of terrain wider than the house.
    #[arg(long)]
    pub terrain: bool,
    /// Stack the house this many times (from 2 an outside stair climbs to the first storey).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=8))]
    pub storeys: u32,
    /// Write no OBJ groups / glTF nodes: only the materials (one per category) tell objects apart.
    #[arg(long)]
    pub no_groups: bool,
    /// Resolution of the baked textures.
    #[arg(long, default_value_t = 50.0)]
    pub texels_per_metre: f32,
    /// Cut each face into N × N quads, for a mesh as dense as a scan (rendering benchmarks).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub subdivide: u32,
}

impl ExportArgs {
    pub fn options(&self) -> mnav_sim::export::ExportOptions {
        mnav_sim::export::ExportOptions {
            terrain: self.terrain,
            storeys: self.storeys,
            groups: !self.no_groups,
            texels_per_metre: self.texels_per_metre,
            subdivide: self.subdivide,
        }
    }
}
