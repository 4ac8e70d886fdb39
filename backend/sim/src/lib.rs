//! The built-in simulator: procedural houses, a differential-drive robot with an RGB-D camera,
//! exact geodesics, an oracle matcher and teach runs, all on the CPU and deterministic for a seed.
//!
//! - [`house::procedural_house`] makes a [`scene::Scene`] (axis-aligned boxes: walls with doors,
//!   furniture with instance ids and categories) from a seed and a [`house::HouseSize`].
//! - [`render::Renderer`] draws RGB, metric depth and instance ids for a [`render::CameraSpec`] at a
//!   [`render::Pose2`]; [`robot::RobotSpec::step`] drives the robot with collisions and sliding.
//! - [`oracle::oracle_matches`] gives exact, occlusion-tested correspondences; [`oracle::NoiseModel`]
//!   degrades them like MASt3R when asked.
//! - [`mesh::load_mesh_scene`] imports a scene from an OBJ (with MTL) or glTF/GLB file a user has;
//!   [`render::Renderer`] ray-casts its triangles and invisible boxes stand in for it in collisions.
//! - [`teach::record_teach`] turns a driven route into a [`mnav_core::TeachRun`] and a goal;
//!   [`episode`] runs the published protocol's tasks with any [`episode::Controller`].
//! - [`geodesic::GeodesicMap`] gives exact shortest paths for the disc robot; [`mesh`] imports
//!   OBJ/glTF scenes; [`realtime::RealTimeRobot`] runs the robot at a camera rate with a watchdog.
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
pub mod export;
pub mod geodesic;
pub mod house;
pub mod mesh;
pub mod metrics;
pub mod navigation;
pub mod oracle;
pub mod realtime;
pub mod render;
pub mod robot;
pub mod route;
pub mod scene;
pub mod split;
pub mod teach;
pub mod texture;
pub mod topdown;
pub mod walkable;

use std::path::PathBuf;
use std::str::FromStr;

use house::{HouseSize, procedural_house};
use mesh::{MeshOptions, UpAxis, load_mesh_scene};

/// Errors of the simulator's public entry points.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(
        "scene {0:?}: expected procedural:SEED[:small|medium|large] or mesh:PATH[?up=y|z][&scale=METRES_PER_UNIT][&level=N]"
    )]
    SceneSyntax(String),
    #[error("{}: cannot read the mesh file: {source}", path.display())]
    MeshRead { path: PathBuf, source: std::io::Error },
    #[error("{}: unknown mesh format; expected a .obj, .gltf or .glb file", path.display())]
    MeshExtension { path: PathBuf },
    #[error("{}: not a usable mesh: {reason}", path.display())]
    MeshFormat { path: PathBuf, reason: String },
    #[error("{}: the mesh has no triangles", path.display())]
    MeshEmpty { path: PathBuf },
    /// A file the mesh refers to (material library, texture, buffer) is missing or unreadable.
    #[error("{}: {}: {reason}", path.display(), file.display())]
    MeshFile {
        path: PathBuf,
        file: PathBuf,
        reason: String,
    },
}

/// Where a scene comes from, as written on the command line:
///
/// - `procedural:SEED[:small|medium|large][?textures=interior|smooth]`: a procedural house (medium
///   by default; [`texture::TextureStyle`], interior by default);
/// - `mesh:PATH`: an OBJ (with its MTL), glTF or GLB file in metres, Y up;
/// - `mesh:PATH?up=z&scale=0.01&level=1`: the same with options, in any order: `up=y|z` (which file
///   axis points up), `scale=S` (metres per file unit, e.g. 0.01 for centimetres) and `level=N`
///   (the storey, from 0 the lowest; default the largest).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SceneSource {
    Procedural {
        seed: u64,
        size: HouseSize,
        textures: texture::TextureStyle,
    },
    Mesh {
        path: PathBuf,
        options: MeshOptions,
    },
}

impl FromStr for SceneSource {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let syntax = || SimError::SceneSyntax(s.to_string());
        if let Some(rest) = s.strip_prefix("procedural:") {
            let (rest, query) = rest.split_once('?').unwrap_or((rest, ""));
            let mut textures = texture::TextureStyle::default();
            for pair in query.split('&').filter(|p| !p.is_empty()) {
                match pair.split_once('=').ok_or_else(syntax)? {
                    ("textures", value) => textures = value.parse().map_err(|_| syntax())?,
                    _ => return Err(syntax()),
                }
            }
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
            return Ok(SceneSource::Procedural { seed, size, textures });
        }
        if let Some(rest) = s.strip_prefix("mesh:") {
            let (path, query) = rest.split_once('?').unwrap_or((rest, ""));
            if path.is_empty() {
                return Err(syntax());
            }
            let mut options = MeshOptions::default();
            for pair in query.split('&').filter(|p| !p.is_empty()) {
                match pair.split_once('=').ok_or_else(syntax)? {
                    ("up", "y" | "Y") => options.up = UpAxis::Y,
                    ("up", "z" | "Z") => options.up = UpAxis::Z,
                    ("level", value) => {
                        options.level = Some(value.parse::<usize>().map_err(|_| syntax())?);
                    }
                    ("scale", value) => {
                        options.scale = value
                            .parse::<f32>()
                            .ok()
                            .filter(|v| v.is_finite() && *v > 0.0)
                            .ok_or_else(syntax)?;
                    }
                    _ => return Err(syntax()),
                }
            }
            return Ok(SceneSource::Mesh {
                path: path.into(),
                options,
            });
        }
        Err(syntax())
    }
}

impl SceneSource {
    pub fn build(&self) -> Result<scene::Scene, SimError> {
        match self {
            SceneSource::Procedural { seed, size, textures } => {
                Ok(procedural_house(*seed, *size).with_textures(*textures))
            }
            SceneSource::Mesh { path, options } => load_mesh_scene(path, options),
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
                size: HouseSize::Medium,
                textures: texture::TextureStyle::Interior,
            }
        );
        assert_eq!(
            "procedural:3:large".parse::<SceneSource>().unwrap(),
            SceneSource::Procedural {
                seed: 3,
                size: HouseSize::Large,
                textures: texture::TextureStyle::Interior,
            }
        );
        let smooth = "procedural:3:small?textures=smooth"
            .parse::<SceneSource>()
            .unwrap();
        let scene = smooth.build().unwrap();
        assert_eq!(scene.textures, texture::TextureStyle::Smooth);
        assert_eq!(
            scene.name, "procedural:3:small?textures=smooth",
            "the name says it"
        );
        assert_eq!(scene.name.parse::<SceneSource>().unwrap(), smooth);
        for bad in [
            "procedural:",
            "procedural:x",
            "procedural:1:huge",
            "procedural:1:small:2",
            "procedural:1?textures=shiny",
            "procedural:1?up=z",
            "house",
            "mesh:",
            "mesh:?up=z",
            "mesh:a.obj?up=x",
            "mesh:a.obj?scale=-1",
            "mesh:a.obj?scale",
            "mesh:a.obj?colour=red",
        ] {
            let err = bad.parse::<SceneSource>().unwrap_err().to_string();
            assert!(err.contains(bad), "{err}");
        }
        assert_eq!(
            "mesh:/tmp/a.obj".parse::<SceneSource>().unwrap(),
            SceneSource::Mesh {
                path: "/tmp/a.obj".into(),
                options: MeshOptions::default()
            }
        );
        assert_eq!(
            "mesh:rooms/flat.glb?scale=0.01&up=z"
                .parse::<SceneSource>()
                .unwrap(),
            SceneSource::Mesh {
                path: "rooms/flat.glb".into(),
                options: MeshOptions {
                    up: UpAxis::Z,
                    scale: 0.01,
                    level: None,
                }
            }
        );
        let missing = "mesh:/nonexistent/dir/a.obj"
            .parse::<SceneSource>()
            .unwrap()
            .build();
        let err = missing.unwrap_err();
        assert!(matches!(err, SimError::MeshRead { .. }), "{err}");
        assert!(err.to_string().contains("/nonexistent/dir/a.obj"), "{err}");
    }
}
