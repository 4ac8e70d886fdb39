//! Pixel-relative topological map and planner (MASt3R-Nav, paper §III-B and §III-C).
//!
//! A teach run is a sequence of frames, each with its own pointmap (3D point per pixel in that
//! frame's camera frame) and pixel correspondences to the next few frames. From it this crate builds
//! a [`PixelMap`]: matched pixels become nodes, correspondences zero-cost edges, and each frame's
//! nodes are joined by 3D distance ([`IntraStrategy`]: EMST by default, Delaunay or complete).
//! Planning ([`PixelMap::plan`]) runs a multi-source Dijkstra from the goal region and gives every
//! node its [`NodeCosts`]. At repeat time a [`Query`] (the live image's pointmap and its matches to
//! submap frames) is turned into a dense [`WayPixelCostmap`] by bridging costs (Eq. 3), the least
//! median reference frame (Eq. 4) and exact min-plus propagation over the query's pointmap (Eq. 5).
//!
//! ```
//! use mnav_core::{BuildOptions, Goal, PixelMap, synthetic::{SceneSpec, synthetic_teach_run}};
//!
//! let scene = synthetic_teach_run(&SceneSpec::small(12));
//! let map = PixelMap::build(&scene.run, &BuildOptions::default())?;
//! let goal = scene.goal.clone();
//! let costs = map.plan(&goal, Some(&scene.run.pointmaps[goal.frame as usize]))?;
//! assert!(costs.reachable_count() > 0);
//! # Ok::<(), mnav_core::CoreError>(())
//! ```
//!
//! The crate does no I/O except reading and writing its own map files ([`PixelMap::save`],
//! [`PixelMap::load`]); the teach-bundle folders are read by `mnav-bundle`.

pub mod atomic_write;
pub mod costmap;
pub mod delaunay;
pub mod depth;
pub mod emst;
mod error;
pub mod geometry;
pub mod goal;
pub mod graph;
pub mod map_file;
pub mod matcher;
pub mod plan;
pub mod query;
pub mod rng;
pub mod simd;
pub mod synthetic;
pub mod union_find;
pub mod verify;
pub mod waypoint;

pub use costmap::{
    CostSources, CpuMinPlus, MinPlusBackend, QueryCostmap, REFERENCE_MATCH_SHARE, WayPixelCostmap,
    dense_costmap,
};
pub use depth::DepthImage;
pub use error::CoreError;
pub use geometry::{ImageSize, PairMatches, Pixel, Point3, Pointmap, TeachRun};
pub use goal::Goal;
pub use graph::{BuildOptions, BuildStats, BuildTimings, CsrGraph, IntraStrategy, PixelMap};
pub use matcher::{ImageGeometry, Matcher, PairCorrespondences};
pub use plan::{GoalSources, NodeCosts};
pub use query::{Query, ReferenceMatches};
pub use verify::{VerifyOptions, verify_matches};
pub use waypoint::Waypoint;
