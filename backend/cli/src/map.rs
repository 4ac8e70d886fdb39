//! `mast3r-nav map …`: the map pipeline on teach-bundle folders.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use mnav_core::IntraStrategy;
use mnav_core::{BuildOptions, Goal, GoalSources, NodeCosts, PixelMap, Pointmap, plan::dijkstra};
use mnav_protocol::{CostmapReport, FrameMedian, MapBuildReport, PlanReport};

use crate::output::{Stages, print_json_line};

#[derive(Debug, Subcommand)]
pub enum MapCommand {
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
pub struct BuildArgs {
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
pub struct PlanArgs {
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
pub struct CostmapArgs {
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
pub struct InspectArgs {
    map: PathBuf,
    #[arg(long)]
    json: bool,
}

/// Runs a `map` command.
pub fn run(command: MapCommand) -> Result<()> {
    match command {
        MapCommand::Build(a) => build(a),
        MapCommand::Plan(a) => plan(a),
        MapCommand::Costmap(a) => costmap(a),
        MapCommand::Inspect(a) => inspect(a),
    }
}

fn build(args: BuildArgs) -> Result<()> {
    let mut stages = Stages::default();
    let clock = Instant::now();
    let mut bundle = mnav_bundle::load_teach_bundle(&args.bundle)?;
    stages.insert("load", clock.elapsed().as_secs_f64());
    if args.verify {
        let clock = Instant::now();
        let dropped = bundle.run.verify_matches(&mnav_core::VerifyOptions::default());
        tracing::info!("{dropped} matches failed the geometric verification");
        stages.insert("verify", clock.elapsed().as_secs_f64());
    }
    if args.min_confidence.is_some() && bundle.run.confidences.is_empty() {
        bail!(
            "--min-confidence needs confidences, but {} has no conf/ folder",
            args.bundle.display()
        );
    }
    let options = BuildOptions {
        intra: args.intra,
        subsample: args.subsample,
        merge: args.merge,
        min_confidence: args.min_confidence,
    };
    let (map, timings) = PixelMap::build_timed(&bundle.run, &options)?;
    stages.insert("nodes", timings.nodes);
    stages.insert("intra", timings.intra);
    if args.merge {
        stages.insert("merge", timings.merge);
    }
    stages.insert("csr", timings.csr);
    let clock = Instant::now();
    let source = std::fs::canonicalize(&args.bundle).unwrap_or_else(|_| args.bundle.clone());
    let bytes = map.save(&args.out, &source.to_string_lossy())?;
    stages.insert("save", clock.elapsed().as_secs_f64());
    tracing::info!(
        nodes = map.node_count(),
        edges = map.edge_count(),
        bytes,
        "map written"
    );
    let stats = map.stats();
    let report = MapBuildReport {
        nodes: map.node_count() as u64,
        intra_edges: stats.intra_edges as u64,
        inter_edges: stats.inter_edges as u64,
        bytes,
        seconds: stages.into_map(),
        frames: Some(map.frame_count() as u64),
        members: Some(stats.members as u64),
        correspondences: Some(stats.correspondences as u64),
        dropped_invalid: Some(stats.dropped_invalid as u64),
    };
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "{}: {} frames, {} nodes, {} intra-frame edges ({}), {} inter-frame edges, {} bytes",
            args.out.display(),
            map.frame_count(),
            report.nodes,
            report.intra_edges,
            options.intra,
            report.inter_edges,
            bytes
        );
        Ok(())
    }
}

/// A loaded map and where its bundle lives.
struct LoadedMap {
    map: PixelMap,
    bundle: PathBuf,
}

fn load_map(path: &Path, bundle: Option<&Path>) -> Result<LoadedMap> {
    let (map, source) = PixelMap::load(path)?;
    let bundle = match bundle {
        Some(b) => b.to_path_buf(),
        None => PathBuf::from(source),
    };
    Ok(LoadedMap { map, bundle })
}

impl LoadedMap {
    fn check_bundle(&self, map_path: &Path) -> Result<()> {
        let meta = mnav_bundle::load_bundle_meta(&self.bundle).with_context(|| {
            format!(
                "{} was built from {}; pass --bundle if the bundle has moved",
                map_path.display(),
                self.bundle.display()
            )
        })?;
        let size = self.map.image_size();
        if meta.width != size.width
            || meta.height != size.height
            || meta.frames as usize != self.map.frame_count()
        {
            bail!(
                "{} has {} frames of {}x{}, but the map has {} frames of {}x{}: not the bundle this map was built from",
                self.bundle.display(),
                meta.frames,
                meta.width,
                meta.height,
                self.map.frame_count(),
                size.width,
                size.height
            );
        }
        Ok(())
    }

    fn pointmap(&self, frame: u32) -> Result<Pointmap> {
        Ok(mnav_bundle::load_frame_pointmap(
            &self.bundle,
            frame,
            self.map.image_size(),
        )?)
    }

    fn goal(&self, goal: Option<&Path>) -> Result<Goal> {
        let path = match goal {
            Some(p) => p.to_path_buf(),
            None => self.bundle.join(mnav_bundle::GOAL_FILE),
        };
        let goal = mnav_bundle::load_goal(&path)
            .with_context(|| "no goal: pass --goal FILE or add goal.json to the bundle".to_string())?;
        mnav_bundle::check_goal(&path, &goal, self.map.frame_count() as u32, self.map.image_size())?;
        Ok(goal)
    }

    /// Goal sources and node costs, timing Dijkstra.
    fn plan(&self, goal: &Goal, stages: &mut Stages) -> Result<(NodeCosts, GoalSources)> {
        let goal_pointmap = self.pointmap(goal.frame)?;
        let sources = GoalSources::resolve(&self.map, goal, Some(&goal_pointmap))?;
        let clock = Instant::now();
        let costs = dijkstra(self.map.graph(), &sources.nodes);
        stages.insert("dijkstra", clock.elapsed().as_secs_f64());
        Ok((costs, sources))
    }
}

fn plan(args: PlanArgs) -> Result<()> {
    let mut stages = Stages::default();
    let clock = Instant::now();
    let loaded = load_map(&args.map, args.bundle.as_deref())?;
    loaded.check_bundle(&args.map)?;
    let goal = loaded.goal(args.goal.as_deref())?;
    stages.insert("load", clock.elapsed().as_secs_f64());
    let (costs, sources) = loaded.plan(&goal, &mut stages)?;
    if let Some(out) = &args.out {
        mnav_bundle::write_npy_f32(out, &[costs.0.len()], &costs.0)?;
    }
    if let Some(dir) = &args.frame_costmaps {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let size = loaded.map.image_size();
        let mut seconds = 0.0;
        for frame in 0..loaded.map.frame_count() as u32 {
            let pm = loaded.pointmap(frame)?;
            let clock = Instant::now();
            let costmap = loaded.map.frame_costmap(frame, &pm, &costs);
            seconds += clock.elapsed().as_secs_f64();
            let path = dir.join(mnav_bundle::frame_file_name(frame));
            mnav_bundle::write_npy_f32(
                &path,
                &[size.height as usize, size.width as usize],
                &costmap.costs,
            )?;
        }
        stages.insert("frame_costmaps", seconds);
    }
    let report = PlanReport {
        reachable_nodes: costs.reachable_count() as u64,
        seconds: stages.into_map(),
        nodes: Some(costs.0.len() as u64),
        goal_via_centroid: sources.via_centroid,
    };
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "goal in frame {} ({} pixels{}): {} of {} nodes reach it",
            goal.frame,
            goal.pixels.len(),
            if sources.via_centroid {
                ", joined through its centroid"
            } else {
                ""
            },
            report.reachable_nodes,
            costs.0.len()
        );
        Ok(())
    }
}

fn costmap(args: CostmapArgs) -> Result<()> {
    let mut stages = Stages::default();
    let clock = Instant::now();
    let loaded = load_map(&args.map, args.bundle.as_deref())?;
    loaded.check_bundle(&args.map)?;
    let goal = loaded.goal(args.goal.as_deref())?;
    let query = mnav_bundle::load_query(&args.query, Some(loaded.map.image_size()))?;
    if query.references.is_empty() {
        bail!(
            "{}: the query has no matches to any map frame",
            args.query.display()
        );
    }
    let frames = loaded.map.frame_count() as u32;
    if let Some(r) = query.references.iter().find(|r| r.frame >= frames) {
        bail!(
            "{}: matches map frame {}, but the map has {frames} frames",
            args.query.display(),
            mnav_bundle::frame_file_name(r.frame)
        );
    }
    let reference_pointmaps = query
        .references
        .iter()
        .map(|r| loaded.pointmap(r.frame))
        .collect::<Result<Vec<_>>>()?;
    stages.insert("load", clock.elapsed().as_secs_f64());
    let (costs, _) = loaded.plan(&goal, &mut stages)?;
    let clock = Instant::now();
    let refs: Vec<&Pointmap> = reference_pointmaps.iter().collect();
    let result = loaded.map.query_costmap(&query, &refs, &costs)?;
    stages.insert("costmap", clock.elapsed().as_secs_f64());
    let size = result.costmap.size;
    mnav_bundle::write_npy_f32(
        &args.out,
        &[size.height as usize, size.width as usize],
        &result.costmap.costs,
    )?;
    let report = CostmapReport {
        reference_frame: result.reference_frame,
        seconds: stages.into_map(),
        medians: result
            .medians
            .iter()
            .map(|&(frame, m)| FrameMedian {
                frame,
                median: m.is_finite().then_some(m),
            })
            .collect(),
        sparse_pixels: result.sparse_pixels as u64,
        finite_pixels: result.costmap.costs.iter().filter(|c| c.is_finite()).count() as u64,
    };
    if args.json {
        print_json_line(&report)
    } else {
        println!(
            "reference frame {} ({} matched pixels with a cost); {} of {} pixels costed -> {}",
            report.reference_frame,
            report.sparse_pixels,
            report.finite_pixels,
            size.pixel_count(),
            args.out.display()
        );
        Ok(())
    }
}

fn inspect(args: InspectArgs) -> Result<()> {
    let (map, source) = PixelMap::load(&args.map)?;
    let bytes = std::fs::metadata(&args.map).map(|m| m.len()).unwrap_or(0);
    let stats = map.stats();
    let size = map.image_size();
    let summary = serde_json::json!({
        "frames": map.frame_count(),
        "width": size.width,
        "height": size.height,
        "nodes": map.node_count(),
        "members": stats.members,
        "intra_edges": stats.intra_edges,
        "inter_edges": stats.inter_edges,
        "intra": map.options().intra.name(),
        "subsample": map.options().subsample,
        "merged": map.is_merged(),
        "bytes": bytes,
        "bundle": source,
    });
    if args.json {
        print_json_line(&summary)
    } else {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        Ok(())
    }
}
