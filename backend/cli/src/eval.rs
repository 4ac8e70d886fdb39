//! `mast3r-nav eval`: every method on the same held-out episodes, in the layout of the paper's
//! Table I (SPL and Soft-SPL per task, averages), standard and as the published code computes them.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use clap::Args;
use mnav_nav::{Episode, Method};
use mnav_sim::SceneSource;
use mnav_sim::episode::{
    AT_OBJECT_DISTANCE, EpisodeSummary, SUCCESS_DISTANCE, Task, run_episode, setup_episode,
};
use mnav_sim::oracle::NoiseModel;
use mnav_sim::route::robot_geodesics;
use mnav_sim::teach::TeachConfig;
use serde_json::{Value, json};

use crate::args::{DriveArgs, EpisodeArgs, ExportArgs, MapOptions};
use crate::output::print_json_line;
use crate::train::FIRST_EVALUATION_SEED;

#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    episodes: EpisodeArgs,
    /// Number of held-out procedural houses (seeds from --seed, at least 10,000), or of teach routes
    /// inside --scene.
    #[arg(long, default_value_t = 10)]
    scenes: u64,
    /// First held-out procedural seed (or the first route seed with --scene).
    #[arg(long, default_value_t = FIRST_EVALUATION_SEED)]
    seed: u64,
    /// Evaluate on routes inside one scene instead: procedural:SEED[:size] or mesh:PATH.
    #[arg(long)]
    scene: Option<SceneSource>,
    /// Textures of the held-out procedural houses: interior or smooth.
    #[arg(long, default_value = "interior")]
    textures: mnav_sim::texture::TextureStyle,
    /// Evaluate each held-out house as a mesh: exported (obj or glb, with the export flags) to a
    /// temporary folder and loaded back as mesh:PATH, so the importer's walkable space, levels and
    /// instances are what the episodes run in.
    #[arg(long)]
    as_mesh: Option<MeshFormat>,
    #[command(flatten)]
    export: ExportArgs,
    /// With --as-mesh, the storey to load (mesh:PATH?level=N); default the largest.
    #[arg(long, requires = "as_mesh")]
    level: Option<usize>,
    /// Methods to run (comma separated): pixelreact, wayobject, analytic, image-relative, labels.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "pixelreact,wayobject,analytic,image-relative"
    )]
    methods: Vec<Method>,
    /// PixelReact weights (WayPixel input); default: the shipped ones.
    #[arg(long)]
    pixelreact_weights: Option<PathBuf>,
    /// ObjectReact-style weights (WayObject input); default: the shipped ones.
    #[arg(long)]
    wayobject_weights: Option<PathBuf>,
    #[command(flatten)]
    drive: DriveArgs,
    #[command(flatten)]
    map: MapOptions,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
}

/// Sums of one (method, task) cell.
#[derive(Debug, Default, Clone)]
struct Cell {
    episodes: usize,
    success: f64,
    spl: f64,
    soft_spl: f64,
    spl_published: f64,
    failures: usize,
    /// Failures that ended at the goal object, on another side than its goal point.
    failed_at_goal_object: usize,
}

impl Cell {
    fn add(&mut self, s: &EpisodeSummary) {
        self.episodes += 1;
        self.success += f64::from(u8::from(s.success));
        self.spl += f64::from(s.spl);
        self.soft_spl += f64::from(s.soft_spl);
        self.spl_published += f64::from(s.spl_published);
        self.failures += usize::from(!s.success);
        self.failed_at_goal_object += usize::from(s.at_goal_object());
    }

    fn mean(&self, v: f64) -> f64 {
        if self.episodes == 0 {
            f64::NAN
        } else {
            v / self.episodes as f64
        }
    }

    fn json(&self) -> Value {
        json!({
            "episodes": self.episodes,
            "success": self.mean(self.success),
            "spl": self.mean(self.spl),
            "soft_spl": self.mean(self.soft_spl),
            "spl_published": self.mean(self.spl_published),
            "failed_at_goal_object": self.failed_at_goal_object,
        })
    }
}

/// The file format of `eval --as-mesh`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MeshFormat {
    Obj,
    Glb,
}

/// A procedural house exported into `dir` and loaded back as a mesh scene.
fn as_mesh(
    house: &mnav_sim::scene::Scene,
    format: MeshFormat,
    args: &EvalArgs,
    dir: &std::path::Path,
) -> Result<mnav_sim::scene::Scene> {
    let extension = match format {
        MeshFormat::Obj => "obj",
        MeshFormat::Glb => "glb",
    };
    let path = dir.join(format!(
        "{}.{extension}",
        house.name.replace([':', '?', '=', '/'], "-")
    ));
    mnav_sim::export::export_scene(house, &args.export.options(), &path)
        .with_context(|| format!("exporting {}", house.name))?;
    let query = args.level.map_or_else(String::new, |l| format!("?level={l}"));
    let source: SceneSource = format!("mesh:{}{query}", path.display()).parse()?;
    let scene = source
        .build()
        .with_context(|| format!("loading {} back", house.name))?;
    for file in [path.with_extension("png"), path.with_extension("mtl"), path] {
        // The next house gets its own files; a file left behind goes with the folder.
        let _ = std::fs::remove_file(file);
    }
    Ok(scene)
}

pub fn eval(args: EvalArgs) -> Result<()> {
    ensure!(
        !args.methods.contains(&Method::Expert),
        "expert is not evaluated (the labels are the privileged reference)"
    );
    ensure!(args.scenes > 0, "--scenes must be at least 1");
    if args.scene.is_none() && args.seed < FIRST_EVALUATION_SEED {
        bail!("held-out procedural seeds start at {FIRST_EVALUATION_SEED} (training uses the seeds below)");
    }
    // Each method's controller options, its weights read once.
    let mut options = Vec::new();
    for &method in &args.methods {
        let path = match method {
            Method::PixelReact => args.pixelreact_weights.as_deref(),
            Method::WayObject => args.wayobject_weights.as_deref(),
            _ => None,
        };
        let weights = match method.cost_input() {
            Some(_) => Some(method.weights(args.drive.network, path, args.map.matcher.into())?),
            None => None,
        };
        options.push((method, args.drive.options(weights)));
    }
    let exports = match args.as_mesh {
        Some(_) => Some(tempfile::tempdir().context("a temporary folder for the exported houses")?),
        None => None,
    };
    let clock = Instant::now();
    let mut cells: BTreeMap<(Method, &'static str), Cell> = BTreeMap::new();
    let mut skipped = 0usize;
    for k in 0..args.scenes {
        let (scene, route_seed) = match &args.scene {
            Some(source) => (source.build()?, args.seed + k),
            None => {
                let house = SceneSource::Procedural {
                    seed: args.seed + k,
                    size: mnav_sim::house::HouseSize::Medium,
                    textures: args.textures,
                }
                .build()?;
                let scene = match (args.as_mesh, &exports) {
                    (Some(format), Some(dir)) => as_mesh(&house, format, &args, dir.path())?,
                    _ => house,
                };
                (scene, 0)
            }
        };
        let config = TeachConfig {
            noise: NoiseModel {
                preset: args.episodes.noise,
                seed: args.seed + k,
            },
            loop_closure: args.map.loop_closure(),
            verify: args.map.verify(),
            ..TeachConfig::default()
        };
        let robot = config.robot;
        let geodesics = robot_geodesics(&scene, &robot);
        for &task in &args.episodes.tasks {
            let Ok(setup) = setup_episode(&scene, &geodesics, &config, task, route_seed) else {
                skipped += 1;
                continue;
            };
            let Ok(map) = args.map.matcher.build(&scene, &setup, &config) else {
                skipped += 1;
                continue;
            };
            let map = map.with_submap(args.map.submap);
            let episode = Episode::new(&scene, &setup, &geodesics, robot).with_episode_map(&map);
            for (method, options) in &options {
                let method = *method;
                let mut controller = method.controller(&episode, options)?;
                let (summary, _) = run_episode(&scene, &geodesics, &robot, &setup, controller.as_mut());
                tracing::info!("{} {task} {}: {:?}", scene.name, method, summary);
                cells.entry((method, task.name())).or_default().add(&summary);
            }
        }
    }
    print_table(&args, &cells);
    let mut methods = serde_json::Map::new();
    for method in &args.methods {
        let mut tasks = serde_json::Map::new();
        for &task in &args.episodes.tasks {
            if let Some(c) = cells.get(&(*method, task.name())) {
                tasks.insert(task.name().to_string(), c.json());
            }
        }
        methods.insert(method.name().to_string(), Value::Object(tasks));
    }
    if args.json {
        print_json_line(&json!({
            "methods": methods,
            "noise": args.episodes.noise.name(),
            "matcher": args.map.matcher.name(),
            "textures": args.textures.name(),
            "scenes": args.scenes,
            "seed": args.seed,
            "episodes_skipped": skipped,
            "seconds": clock.elapsed().as_secs_f64(),
        }))?;
    }
    Ok(())
}

/// Table I layout: one row per method, SPL and SSPL per task, then the averages; then the published
/// code's SPL variant, and the object-vs-pixel comparison.
fn print_table(args: &EvalArgs, cells: &BTreeMap<(Method, &'static str), Cell>) {
    let mut header = String::from("| Method |");
    let mut rule = String::from("|---|");
    for task in &args.episodes.tasks {
        header.push_str(&format!(" {} SPL | {} SSPL |", task.name(), task.name()));
        rule.push_str("---|---|");
    }
    header.push_str(" Avg SPL | Avg SSPL |");
    rule.push_str("---|---|");
    println!("{header}\n{rule}");
    let pct = |v: f64| {
        if v.is_nan() {
            "-".to_string()
        } else {
            format!("{:.2}", 100.0 * v)
        }
    };
    for method in &args.methods {
        let mut row = format!("| {method} |");
        let (mut spl, mut sspl, mut n) = (0.0, 0.0, 0usize);
        for &task in &args.episodes.tasks {
            let c = cells.get(&(*method, task.name())).cloned().unwrap_or_default();
            let (a, b) = (c.mean(c.spl), c.mean(c.soft_spl));
            row.push_str(&format!(" {} | {} |", pct(a), pct(b)));
            if !a.is_nan() {
                spl += a;
                sspl += b;
                n += 1;
            }
        }
        let avg = |v: f64| if n == 0 { f64::NAN } else { v / n as f64 };
        row.push_str(&format!(" {} | {} |", pct(avg(spl)), pct(avg(sspl))));
        println!("{row}");
    }
    println!(
        "\nSPL as the published code computes it (path / max(shortest, path), about the success rate):\n"
    );
    println!(
        "| Method |{}",
        args.episodes
            .tasks
            .iter()
            .map(|t| format!(" {} |", t.name()))
            .collect::<String>()
    );
    println!("|---|{}", "---|".repeat(args.episodes.tasks.len()));
    for method in &args.methods {
        let row: String = args
            .episodes
            .tasks
            .iter()
            .map(|&t| {
                let c = cells.get(&(*method, t.name())).cloned().unwrap_or_default();
                format!(" {} |", pct(c.mean(c.spl_published)))
            })
            .collect();
        println!("| {method} |{row}");
    }
    let object_goal_tasks: Vec<Task> = args
        .episodes
        .tasks
        .iter()
        .copied()
        .filter(|t| t.goal_is_object())
        .collect();
    if !object_goal_tasks.is_empty() {
        println!(
            "\nFailures that ended at the goal object (within {AT_OBJECT_DISTANCE} m of it, more than {SUCCESS_DISTANCE} m from its goal point):\n"
        );
        for &t in &object_goal_tasks {
            let counts: Vec<String> = args
                .methods
                .iter()
                .map(|m| {
                    let c = cells.get(&(*m, t.name())).cloned().unwrap_or_default();
                    format!("{m} {} of {}", c.failed_at_goal_object, c.failures)
                })
                .collect();
            println!("- {}: {}", t.name(), counts.join(", "));
        }
    }
    if args.methods.contains(&Method::PixelReact) && args.methods.contains(&Method::WayObject) {
        println!("\nObject vs pixel (standard SPL, PixelReact − WayObject):\n");
        for &t in &args.episodes.tasks {
            let p = cells
                .get(&(Method::PixelReact, t.name()))
                .cloned()
                .unwrap_or_default();
            let o = cells
                .get(&(Method::WayObject, t.name()))
                .cloned()
                .unwrap_or_default();
            println!(
                "- {}: {} vs {} ({:+.2})",
                t.name(),
                pct(p.mean(p.spl)),
                pct(o.mean(o.spl)),
                100.0 * (p.mean(p.spl) - o.mean(o.spl))
            );
        }
    }
}
