//! `mast3r-nav eval`: every method on the same held-out episodes, in the layout of the paper's
//! Table I (SPL and Soft-SPL per task, averages), standard and as the published code computes them.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail, ensure};
use clap::Args;
use mnav_control::CostInput;
use mnav_sim::SceneSource;
use mnav_sim::episode::{
    AT_OBJECT_DISTANCE, Controller, EpisodeSummary, SUCCESS_DISTANCE, Task, run_episode, setup_episode,
};
use mnav_sim::navigation::NavigationMap;
use mnav_sim::oracle::{NoiseModel, NoisePreset};
use mnav_sim::route::robot_geodesics;
use mnav_sim::teach::{LoopClosure, TeachConfig};
use serde_json::{Value, json};

use crate::controllers::{
    AnalyticController, ImageRelativeController, LabelController, LearntController, with_recovery,
};
use crate::output::print_json_line;
use crate::train_cmd::{FIRST_EVALUATION_SEED, network_config};

/// Methods in the table's order.
const METHODS: [&str; 5] = ["pixelreact", "wayobject", "analytic", "image-relative", "labels"];

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Tasks to run.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "imitate,alt-goal,shortcut,reverse"
    )]
    tasks: Vec<Task>,
    /// Number of held-out procedural houses (seeds from --seed, at least 10,000), or of teach routes
    /// inside --scene.
    #[arg(long, default_value_t = 10)]
    scenes: u64,
    /// First held-out procedural seed (or the first route seed with --scene).
    #[arg(long, default_value_t = FIRST_EVALUATION_SEED)]
    seed: u64,
    /// Oracle matcher noise: none or mast3r-like.
    #[arg(long, default_value = "mast3r-like")]
    noise: NoisePreset,
    /// Evaluate on routes inside one scene instead: procedural:SEED[:size] or mesh:PATH.
    #[arg(long)]
    scene: Option<SceneSource>,
    /// Methods to run (comma separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "pixelreact,wayobject,analytic,image-relative"
    )]
    methods: Vec<String>,
    /// PixelReact weights (WayPixel input); default: the shipped ones.
    #[arg(long)]
    pixelreact_weights: Option<PathBuf>,
    /// ObjectReact-style weights (WayObject input); default: the shipped ones.
    #[arg(long)]
    wayobject_weights: Option<PathBuf>,
    /// Network size of both weight files: small or published.
    #[arg(long, default_value = "small")]
    network: String,
    /// Drive without the stall recovery (backing out when odometry shows the robot pushing against
    /// something) that every method otherwise gets.
    #[arg(long)]
    no_recovery: bool,
    /// Earlier views whose network embeddings the learnt methods average with the current one (the
    /// published `goal_uses_context` uses 5; 0 reads the current view alone); default: what each
    /// weights file was trained for.
    #[arg(long)]
    context: Option<usize>,
    #[command(flatten)]
    map: MapOptions,
    /// Print one JSON line as the last line.
    #[arg(long)]
    json: bool,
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
    no_loop_closure: bool,
    /// Keep every match the matcher reports, as published (no geometric verification of the map's
    /// and the views' matches).
    #[arg(long)]
    no_verify: bool,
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

pub fn eval(args: EvalArgs) -> Result<()> {
    for m in &args.methods {
        ensure!(
            METHODS.contains(&m.as_str()),
            "unknown method {m:?} (expected one of {METHODS:?})"
        );
    }
    ensure!(args.scenes > 0, "--scenes must be at least 1");
    if args.scene.is_none() && args.seed < FIRST_EVALUATION_SEED {
        bail!("held-out procedural seeds start at {FIRST_EVALUATION_SEED} (training uses the seeds below)");
    }
    let network = network_config(&args.network)?;
    let read = |path: &Option<PathBuf>, method: &str| -> Result<Option<Vec<u8>>> {
        if !args.methods.iter().any(|m| m == method) {
            return Ok(None);
        }
        crate::shipped::load(method, &args.network, path.as_deref()).map(Some)
    };
    let pixelreact_weights = read(&args.pixelreact_weights, "pixelreact")?;
    let wayobject_weights = read(&args.wayobject_weights, "wayobject")?;
    let clock = Instant::now();
    let mut cells: BTreeMap<(String, &'static str), Cell> = BTreeMap::new();
    let mut skipped = 0usize;
    for k in 0..args.scenes {
        let (scene, route_seed) = match &args.scene {
            Some(source) => (source.build()?, args.seed + k),
            None => (
                SceneSource::Procedural {
                    seed: args.seed + k,
                    size: mnav_sim::house::HouseSize::Medium,
                }
                .build()?,
                0,
            ),
        };
        let config = TeachConfig {
            noise: NoiseModel {
                preset: args.noise,
                seed: args.seed + k,
            },
            loop_closure: args.map.loop_closure(),
            verify: args.map.verify(),
            ..TeachConfig::default()
        };
        let robot = config.robot;
        let geodesics = robot_geodesics(&scene, &robot);
        for &task in &args.tasks {
            let Ok(setup) = setup_episode(&scene, &geodesics, &config, task, route_seed) else {
                skipped += 1;
                continue;
            };
            let Ok(nav) = NavigationMap::build(&scene, &setup, &config) else {
                skipped += 1;
                continue;
            };
            let nav = nav.with_submap(args.map.submap);
            for method in &args.methods {
                let controller: Box<dyn Controller + '_> = match method.as_str() {
                    name @ ("pixelreact" | "wayobject") => {
                        let (weights, input) = if name == "pixelreact" {
                            (&pixelreact_weights, CostInput::WayPixel)
                        } else {
                            (&wayobject_weights, CostInput::WayObject)
                        };
                        Box::new(
                            LearntController::new(
                                name,
                                &scene,
                                &nav,
                                weights.as_deref().unwrap_or_default(),
                                &network,
                                input,
                            )?
                            .with_context_override(args.context),
                        )
                    }
                    "analytic" => Box::new(AnalyticController::new(&scene, &nav)),
                    "labels" => Box::new(LabelController::new(&geodesics, setup.goal)),
                    _ => Box::new(ImageRelativeController::new(&scene, &nav)),
                };
                let mut controller = with_recovery(controller, args.no_recovery);
                let (summary, _) = run_episode(&scene, &geodesics, &robot, &setup, controller.as_mut());
                tracing::info!("{} {task} {}: {:?}", scene.name, method, summary);
                cells
                    .entry((method.clone(), task.name()))
                    .or_default()
                    .add(&summary);
            }
        }
    }
    print_table(&args, &cells);
    let mut methods = serde_json::Map::new();
    for method in &args.methods {
        let mut tasks = serde_json::Map::new();
        for &task in &args.tasks {
            if let Some(c) = cells.get(&(method.clone(), task.name())) {
                tasks.insert(task.name().to_string(), c.json());
            }
        }
        methods.insert(method.clone(), Value::Object(tasks));
    }
    if args.json {
        print_json_line(&json!({
            "methods": methods,
            "noise": args.noise.name(),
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
fn print_table(args: &EvalArgs, cells: &BTreeMap<(String, &'static str), Cell>) {
    let mut header = String::from("| Method |");
    let mut rule = String::from("|---|");
    for task in &args.tasks {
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
        for &task in &args.tasks {
            let c = cells
                .get(&(method.clone(), task.name()))
                .cloned()
                .unwrap_or_default();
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
        args.tasks
            .iter()
            .map(|t| format!(" {} |", t.name()))
            .collect::<String>()
    );
    println!("|---|{}", "---|".repeat(args.tasks.len()));
    for method in &args.methods {
        let row: String = args
            .tasks
            .iter()
            .map(|&t| {
                let c = cells
                    .get(&(method.clone(), t.name()))
                    .cloned()
                    .unwrap_or_default();
                format!(" {} |", pct(c.mean(c.spl_published)))
            })
            .collect();
        println!("| {method} |{row}");
    }
    let object_goal_tasks: Vec<Task> = args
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
                    let c = cells.get(&(m.clone(), t.name())).cloned().unwrap_or_default();
                    format!("{m} {} of {}", c.failed_at_goal_object, c.failures)
                })
                .collect();
            println!("- {}: {}", t.name(), counts.join(", "));
        }
    }
    if args.methods.iter().any(|m| m == "pixelreact") && args.methods.iter().any(|m| m == "wayobject") {
        println!("\nObject vs pixel (standard SPL, PixelReact − WayObject):\n");
        for &t in &args.tasks {
            let p = cells
                .get(&("pixelreact".to_string(), t.name()))
                .cloned()
                .unwrap_or_default();
            let o = cells
                .get(&("wayobject".to_string(), t.name()))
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
