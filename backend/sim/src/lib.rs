//! The built-in simulator: procedural houses, a differential-drive robot with an RGB-D camera,
//! exact geodesics, an oracle matcher and teach runs, all on the CPU and deterministic for a seed.
//!
//! - [`house::procedural_house`] makes a [`scene::Scene`] (axis-aligned boxes: walls with doors,
//!   furniture with instance ids and categories) from a seed and a [`house::HouseSize`].
//! - [`render::Renderer`] draws RGB, metric depth and instance ids for a [`render::CameraSpec`] at a
//!   [`render::Pose2`]; [`robot::RobotSpec::step`] drives the robot with collisions and sliding.
//! - [`oracle::oracle_matches`] gives exact, occlusion-tested correspondences; [`oracle::NoiseModel`]
//!   degrades them like MASt3R when asked.
//! - [`teach::record_teach`] turns a driven route into a [`mnav_core::TeachRun`] and a goal.
//!
//! ```
//! use mnav_sim::{SceneSource, render::{CameraSpec, Frame, Pose2, Renderer}};
//!
//! let scene = "procedural:7:small".parse::<SceneSource>()?.build()?;
//! let mut frame = Frame::default();
//! let room = scene.rooms[0].rect.centre();
//! Renderer::new().render(&scene, &CameraSpec::default(), &Pose2 { x: room[0], z: room[1], yaw: 0.0 }, &mut frame);
//! assert_eq!(frame.depth.len(), 320 * 240);
//! # Ok::<(), mnav_sim::SimError>(())
//! ```

pub mod episode;
pub mod geodesic;
pub mod house;
pub mod metrics;
pub mod oracle;
pub mod render;
pub mod robot;
pub mod route;
pub mod scene;
pub mod teach;
pub mod topdown;

use std::str::FromStr;

use house::{HouseSize, procedural_house};

/// Errors of the simulator's public entry points.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("scene {0:?}: expected procedural:SEED[:small|medium|large] or mesh:PATH")]
    SceneSyntax(String),
    #[error("scene {0:?}: mesh import is not available yet; use a procedural:SEED scene")]
    MeshUnsupported(String),
}

/// Where a scene comes from, as written on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SceneSource {
    Procedural { seed: u64, size: HouseSize },
    Mesh(std::path::PathBuf),
}

impl FromStr for SceneSource {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let syntax = || SimError::SceneSyntax(s.to_string());
        if let Some(rest) = s.strip_prefix("procedural:") {
            let mut parts = rest.split(':');
            let seed = parts
                .next()
                .and_then(|p| p.parse::<u64>().ok())
                .ok_or_else(syntax)?;
            let size = match parts.next() {
                None => HouseSize::Medium,
                Some(name) => HouseSize::parse(name).ok_or_else(syntax)?,
            };
            if parts.next().is_some() {
                return Err(syntax());
            }
            return Ok(SceneSource::Procedural { seed, size });
        }
        if let Some(path) = s.strip_prefix("mesh:").filter(|p| !p.is_empty()) {
            return Ok(SceneSource::Mesh(path.into()));
        }
        Err(syntax())
    }
}

impl SceneSource {
    pub fn build(&self) -> Result<scene::Scene, SimError> {
        match self {
            SceneSource::Procedural { seed, size } => Ok(procedural_house(*seed, *size)),
            SceneSource::Mesh(path) => Err(SimError::MeshUnsupported(path.display().to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_names_parse() {
        assert_eq!(
            "procedural:12".parse::<SceneSource>().unwrap(),
            SceneSource::Procedural {
                seed: 12,
                size: HouseSize::Medium
            }
        );
        assert_eq!(
            "procedural:3:large".parse::<SceneSource>().unwrap(),
            SceneSource::Procedural {
                seed: 3,
                size: HouseSize::Large
            }
        );
        for bad in [
            "procedural:",
            "procedural:x",
            "procedural:1:huge",
            "procedural:1:small:2",
            "house",
            "mesh:",
        ] {
            let err = bad.parse::<SceneSource>().unwrap_err().to_string();
            assert!(err.contains(bad), "{err}");
        }
        assert!(matches!(
            "mesh:/tmp/a.obj".parse::<SceneSource>().unwrap().build(),
            Err(SimError::MeshUnsupported(_))
        ));
    }
}
