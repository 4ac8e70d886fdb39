//! The 3D view: the meshcat viewer's protocol (msgpack `set_object` / `set_transform` / `delete`
//! commands, three.js JSON 4.5 objects, typed arrays as msgpack extension types) over our own
//! WebSocket, `/api/v1/meshcat?map=ID`. It shows the map frames' pointmaps (coloured by their
//! images), the graph's edges and the robot, Z up.
//!
//! A pixel-relative map has no global frame: frames are placed for display only, at the simulator's
//! ground-truth poses, or at the recording's odometry for other robots.
//!
//! A map's scene is built and encoded once and shared by all its viewers ([`SceneCache`]: the
//! newest [`CACHED_SCENES`] maps, one build at a time); at most [`MAX_VIEWERS`] viewers at once.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use mnav_robot::sim_node::ros_pose;
use mnav_sim::render::{Pose2, camera_to_world};
use nalgebra::{Isometry2, Isometry3, Point2, Vector3};

use crate::App;
use crate::api::error::ApiError;
use crate::maps::{LoadedMap, MapSource};

/// A msgpack value (the subset meshcat needs).
#[derive(Debug, Clone, PartialEq)]
pub enum Mp {
    Nil,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Array(Vec<Mp>),
    Map(Vec<(String, Mp)>),
    /// An extension type: meshcat's typed arrays (0x12 Uint8Array, 0x16 Uint32Array, 0x17 Float32Array).
    Ext(i8, Vec<u8>),
}

impl Mp {
    pub fn map(entries: impl IntoIterator<Item = (&'static str, Mp)>) -> Self {
        Mp::Map(entries.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
    }

    pub fn str(s: &str) -> Self {
        Mp::Str(s.to_string())
    }

    /// Encodes to msgpack bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.write(&mut out);
        out
    }

    fn write(&self, out: &mut Vec<u8>) {
        match self {
            Mp::Nil => out.push(0xc0),
            Mp::Bool(b) => out.push(if *b { 0xc3 } else { 0xc2 }),
            Mp::Int(i) => write_int(out, *i),
            Mp::Float(f) => {
                out.push(0xcb);
                out.extend_from_slice(&f.to_be_bytes());
            }
            Mp::Str(s) => {
                write_len(out, s.len(), [0xa0, 0xd9, 0xda, 0xdb], 31);
                out.extend_from_slice(s.as_bytes());
            }
            Mp::Array(items) => {
                write_len(out, items.len(), [0x90, 0x00, 0xdc, 0xdd], 15);
                for item in items {
                    item.write(out);
                }
            }
            Mp::Map(entries) => {
                write_len(out, entries.len(), [0x80, 0x00, 0xde, 0xdf], 15);
                for (k, v) in entries {
                    Mp::Str(k.clone()).write(out);
                    v.write(out);
                }
            }
            Mp::Ext(kind, data) => {
                let n = data.len();
                if n <= 0xff {
                    out.push(0xc7);
                    out.push(n as u8);
                } else if n <= 0xffff {
                    out.push(0xc8);
                    out.extend_from_slice(&(n as u16).to_be_bytes());
                } else {
                    out.push(0xc9);
                    out.extend_from_slice(&(n as u32).to_be_bytes());
                }
                out.push(*kind as u8);
                out.extend_from_slice(data);
            }
        }
    }
}

/// A length prefix: fix form (`tags[0] | n`) up to `fix_max`, then 8 (strings only), 16 and 32 bits.
fn write_len(out: &mut Vec<u8>, n: usize, tags: [u8; 4], fix_max: usize) {
    if n <= fix_max {
        out.push(tags[0] | n as u8);
    } else if tags[1] != 0 && n <= 0xff {
        out.push(tags[1]);
        out.push(n as u8);
    } else if n <= 0xffff {
        out.push(tags[2]);
        out.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        out.push(tags[3]);
        out.extend_from_slice(&(n as u32).to_be_bytes());
    }
}

fn write_int(out: &mut Vec<u8>, i: i64) {
    if (0..=0x7f).contains(&i) {
        out.push(i as u8);
    } else if (-32..0).contains(&i) {
        out.push(i as i8 as u8);
    } else {
        out.push(0xd3);
        out.extend_from_slice(&i.to_be_bytes());
    }
}

/// A three.js BufferAttribute of `f32` triples, as meshcat packs numpy arrays.
fn float_attribute(values: &[f32]) -> Mp {
    let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Mp::map([
        ("itemSize", Mp::Int(3)),
        ("type", Mp::str("Float32Array")),
        ("array", Mp::Ext(0x17, bytes)),
        ("normalized", Mp::Bool(false)),
    ])
}

/// A pose as meshcat's column-major 4×4 matrix (nalgebra stores matrices column-major).
pub fn transform(pose: &Isometry3<f64>) -> Vec<f64> {
    pose.to_homogeneous().as_slice().to_vec()
}

/// A planar pose (Z up) lifted to 3-D: a turn about Z, then a translation on the floor at `height`.
fn planar(pose: &Isometry2<f64>, height: f64) -> Isometry3<f64> {
    Isometry3::new(
        Vector3::new(pose.translation.x, pose.translation.y, height),
        Vector3::z() * pose.rotation.angle(),
    )
}

fn object(path: &str, kind: &str, geometry: Mp, material: Mp, matrix: Vec<f64>) -> Mp {
    let uuid = |what: &str| Mp::Str(format!("{path}#{what}"));
    let with_uuid = |m: Mp, what: &str| match m {
        Mp::Map(mut entries) => {
            entries.insert(0, ("uuid".into(), uuid(what)));
            Mp::Map(entries)
        }
        other => other,
    };
    Mp::map([
        ("type", Mp::str("set_object")),
        ("path", Mp::str(path)),
        (
            "object",
            Mp::map([
                (
                    "metadata",
                    Mp::map([("version", Mp::Float(4.5)), ("type", Mp::str("Object"))]),
                ),
                ("geometries", Mp::Array(vec![with_uuid(geometry, "geometry")])),
                ("materials", Mp::Array(vec![with_uuid(material, "material")])),
                (
                    "object",
                    Mp::map([
                        ("uuid", uuid("object")),
                        ("type", Mp::str(kind)),
                        ("geometry", uuid("geometry")),
                        ("material", uuid("material")),
                        ("matrix", Mp::Array(matrix.into_iter().map(Mp::Float).collect())),
                    ]),
                ),
            ]),
        ),
    ])
}

/// A point cloud (`positions` and `colours` as xyz / rgb triples, colours 0..1).
pub fn point_cloud(path: &str, positions: &[f32], colours: &[f32], size: f64) -> Mp {
    let geometry = Mp::map([
        ("type", Mp::str("BufferGeometry")),
        (
            "data",
            Mp::map([(
                "attributes",
                Mp::map([
                    ("position", float_attribute(positions)),
                    ("color", float_attribute(colours)),
                ]),
            )]),
        ),
    ]);
    let material = Mp::map([
        ("type", Mp::str("PointsMaterial")),
        ("color", Mp::Int(0xffffff)),
        ("size", Mp::Float(size)),
        ("vertexColors", Mp::Int(2)),
    ]);
    object(
        path,
        "Points",
        geometry,
        material,
        transform(&Isometry3::identity()),
    )
}

/// Line segments between consecutive pairs of `positions`.
pub fn segments(path: &str, positions: &[f32], colour: i64) -> Mp {
    let geometry = Mp::map([
        ("type", Mp::str("BufferGeometry")),
        (
            "data",
            Mp::map([("attributes", Mp::map([("position", float_attribute(positions))]))]),
        ),
    ]);
    let material = Mp::map([
        ("type", Mp::str("LineBasicMaterial")),
        ("color", Mp::Int(colour)),
        ("linewidth", Mp::Float(1.0)),
        ("vertexColors", Mp::Int(0)),
    ]);
    object(
        path,
        "LineSegments",
        geometry,
        material,
        transform(&Isometry3::identity()),
    )
}

/// The robot: a box 0.4 × 0.3 × 0.25 m, its origin on the floor.
pub fn robot_box(path: &str) -> Mp {
    let geometry = Mp::map([
        ("type", Mp::str("BoxGeometry")),
        ("width", Mp::Float(0.4)),
        ("height", Mp::Float(0.3)),
        ("depth", Mp::Float(0.25)),
    ]);
    let material = Mp::map([
        ("type", Mp::str("MeshLambertMaterial")),
        ("color", Mp::Int(0xf08c14)),
        ("reflectivity", Mp::Float(0.5)),
    ]);
    object(
        path,
        "Mesh",
        geometry,
        material,
        transform(&Isometry3::translation(0.0, 0.0, 0.125)),
    )
}

pub fn set_transform(path: &str, matrix: Vec<f64>) -> Mp {
    Mp::map([
        ("type", Mp::str("set_transform")),
        ("path", Mp::str(path)),
        ("matrix", Mp::Array(matrix.into_iter().map(Mp::Float).collect())),
    ])
}

pub fn delete(path: &str) -> Mp {
    Mp::map([("type", Mp::str("delete")), ("path", Mp::str(path))])
}

/// Where map frame `i` is drawn: a function from its camera-frame points to Z-up display points.
fn placer(loaded: &LoadedMap, odometry: &[Isometry2<f64>]) -> impl Fn(usize, [f32; 3]) -> [f32; 3] + use<> {
    let sim = match &loaded.source {
        MapSource::Sim {
            recording, config, ..
        } => Some((
            recording.poses.clone(),
            // The rendered frames' eye heights (local floors); the mount height where none were.
            recording.frames.iter().map(|f| f.eye).collect::<Vec<_>>(),
            config.camera.mount_height,
        )),
        MapSource::Images { .. } => None,
    };
    let odometry = odometry.to_vec();
    move |i, p| match &sim {
        Some((poses, eyes, height)) => {
            let w = camera_to_world(&poses[i], eyes.get(i).copied().unwrap_or(*height), &p);
            [w[0], -w[2], w[1]]
        }
        None => {
            let pose = odometry.get(i).copied().unwrap_or_else(Isometry2::identity);
            // Camera (x right, y down, z forward) to the robot (x forward, y left, z up), 0.4 m up.
            let (f, l, u) = (f64::from(p[2]), -f64::from(p[0]), 0.4 - f64::from(p[1]));
            let w = pose * Point2::new(f, l);
            [w.x as f32, w.y as f32, u as f32]
        }
    }
}

/// Every pixel this many pixels apart (in x and y) is drawn.
const POINT_STRIDE: u32 = 4;
/// Graph edges drawn at most.
const MAX_EDGES: usize = 60_000;

/// The commands that draw a map: one point cloud per frame, then the graph's edges. Everything is
/// shifted by the returned offset so that the first frame's camera is at the origin, where the
/// viewer looks.
pub fn map_scene(loaded: &LoadedMap, odometry: &[Isometry2<f64>]) -> (Vec<Mp>, [f32; 2]) {
    let absolute = placer(loaded, odometry);
    let first = absolute(0, [0.0; 3]);
    let offset = [first[0], first[1]];
    let place = |i: usize, p: [f32; 3]| {
        let w = absolute(i, p);
        [w[0] - offset[0], w[1] - offset[1], w[2]]
    };
    let run = loaded.run();
    let images: Vec<Option<(Vec<u8>, u32)>> = (0..run.pointmaps.len() as u32)
        .map(|i| {
            let path = loaded
                .row
                .dir
                .join(mnav_bundle::FRAMES_FOLDER)
                .join(mnav_bundle::frame_image_name(i));
            image::open(&path).ok().map(|img| {
                let rgb = img.to_rgb8();
                let w = rgb.width();
                (rgb.into_raw(), w)
            })
        })
        .collect();
    let mut commands = vec![delete("/meshcat/map")];
    for (i, pointmap) in run.pointmaps.iter().enumerate() {
        let size = pointmap.size();
        let (mut positions, mut colours) = (Vec::new(), Vec::new());
        for y in (0..size.height).step_by(POINT_STRIDE as usize) {
            for x in (0..size.width).step_by(POINT_STRIDE as usize) {
                let Some(p) = pointmap.get(mnav_core::Pixel { x, y }) else {
                    continue;
                };
                positions.extend_from_slice(&place(i, p));
                let rgb = images[i]
                    .as_ref()
                    .and_then(|(data, w)| {
                        data.get(((y * w + x) * 3) as usize..((y * w + x) * 3 + 3) as usize)
                    })
                    .map_or([0.7, 0.7, 0.7], |c| [0, 1, 2].map(|k| f32::from(c[k]) / 255.0));
                colours.extend_from_slice(&rgb);
            }
        }
        commands.push(point_cloud(
            &format!("/meshcat/map/frames/{i:03}"),
            &positions,
            &colours,
            0.02,
        ));
    }
    // Each node where it first appears.
    let map = &loaded.map;
    let mut node_position: Vec<Option<[f32; 3]>> = vec![None; map.node_count()];
    for f in 0..map.frame_count() as u32 {
        for (k, member) in map.frame_members(f).enumerate() {
            let node = map.member_node(member) as usize;
            if node_position[node].is_none()
                && let Some(p) = map.frame_points(f).get(k)
            {
                node_position[node] = Some(place(f as usize, *p));
            }
        }
    }
    let mut lines = Vec::new();
    for (a, b, _) in map.graph().undirected_edges().take(MAX_EDGES) {
        if let (Some(pa), Some(pb)) = (node_position[a as usize], node_position[b as usize]) {
            lines.extend_from_slice(&pa);
            lines.extend_from_slice(&pb);
        }
    }
    commands.push(segments("/meshcat/map/graph", &lines, 0x2458d6));
    (commands, offset)
}

/// The robot's display pose (Z up): the simulator's truth, else odometry.
fn robot_pose(app: &App) -> Option<Isometry2<f64>> {
    if let Some(sim) = crate::api::sim::sim_pose(app) {
        let [x, z, yaw] = sim.pose;
        return Some(ros_pose(&Pose2 { x, z, yaw }));
    }
    Some(mnav_robot::link::RobotLink::odometry(app.robot.link.as_ref())?.pose())
}

/// Maps whose encoded scenes are kept.
pub const CACHED_SCENES: usize = 2;
/// 3D viewers at most.
pub const MAX_VIEWERS: usize = 16;

/// A map's scene, encoded: the commands and the display offset of the robot.
#[derive(Debug)]
pub struct BuiltScene {
    pub commands: Vec<axum::body::Bytes>,
    pub offset: [f32; 2],
}

/// Built scenes by map id, newest last, and the viewers' slots.
#[derive(Debug)]
pub struct SceneCache {
    scenes: tokio::sync::Mutex<Vec<(i64, Arc<BuiltScene>)>>,
    viewers: Arc<tokio::sync::Semaphore>,
    builds: std::sync::atomic::AtomicU64,
}

impl Default for SceneCache {
    fn default() -> Self {
        Self {
            scenes: tokio::sync::Mutex::default(),
            viewers: Arc::new(tokio::sync::Semaphore::new(MAX_VIEWERS)),
            builds: std::sync::atomic::AtomicU64::new(0),
        }
    }
}

impl SceneCache {
    /// The scene of `row`, built now if it is not cached (builds wait for each other: one map in
    /// memory at a time).
    pub async fn get(&self, app: &Arc<App>, row: crate::store::MapRow) -> anyhow::Result<Arc<BuiltScene>> {
        let id = row.public.id;
        let mut scenes = self.scenes.lock().await;
        if let Some(at) = scenes.iter().position(|(k, _)| *k == id) {
            let entry = scenes.remove(at);
            let scene = entry.1.clone();
            scenes.push(entry);
            return Ok(scene);
        }
        self.builds.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let worker = app.clone();
        let built = tokio::task::spawn_blocking(move || {
            let odometry: Vec<Isometry2<f64>> = worker
                .store
                .frames(row.public.recording)
                .map(|f| f.iter().map(crate::store::odometry_pose).collect())
                .unwrap_or_default();
            LoadedMap::load(row, &worker.scenes).map(|loaded| {
                let (commands, offset) = map_scene(&loaded, &odometry);
                BuiltScene {
                    commands: commands.iter().map(|c| c.encode().into()).collect(),
                    offset,
                }
            })
        })
        .await??;
        let scene = Arc::new(built);
        scenes.push((id, scene.clone()));
        if scenes.len() > CACHED_SCENES {
            scenes.remove(0);
        }
        Ok(scene)
    }

    /// How many scenes have been built since the server started.
    pub fn builds(&self) -> u64 {
        self.builds.load(std::sync::atomic::Ordering::Relaxed)
    }
}

#[derive(Debug, serde::Deserialize)]
pub struct MeshcatQuery {
    /// The map to draw (default: the newest).
    pub map: Option<i64>,
}

pub async fn upgrade(
    State(app): State<Arc<App>>,
    Query(query): Query<MeshcatQuery>,
    ws: WebSocketUpgrade,
) -> Response {
    let row = match query.map {
        Some(id) => app.store.map(id),
        None => app.store.maps().map(|m| m.into_iter().last()),
    };
    let row = match row {
        Ok(r) => r,
        Err(e) => return ApiError::from(e).into_response(),
    };
    if let (Some(id), None) = (query.map, &row) {
        return ApiError::not_found(format!("no map {id}")).into_response();
    }
    let Ok(permit) = app.meshcat.viewers.clone().try_acquire_owned() else {
        return ApiError::new(
            axum::http::StatusCode::SERVICE_UNAVAILABLE,
            format!("{MAX_VIEWERS} 3D viewers are open already; close one"),
        )
        .into_response();
    };
    ws.on_upgrade(move |socket| async move {
        session(app, socket, row).await;
        drop(permit);
    })
}

async fn session(app: Arc<App>, socket: WebSocket, row: Option<crate::store::MapRow>) {
    let (mut tx, mut rx) = socket.split();
    let mut offset = [0f32; 2];
    if let Some(row) = row {
        match app.meshcat.get(&app, row).await {
            Ok(scene) => {
                offset = scene.offset;
                for command in &scene.commands {
                    if tx.send(Message::Binary(command.clone())).await.is_err() {
                        return;
                    }
                }
            }
            Err(e) => tracing::warn!("3D view: {e:#}"),
        }
    }
    let robot = robot_box("/meshcat/robot").encode();
    if tx.send(Message::Binary(robot.into())).await.is_err() {
        return;
    }
    let mut ticker = tokio::time::interval(Duration::from_millis(100));
    let mut shutdown = app.shutdown.subscribe();
    loop {
        tokio::select! {
            _ = ticker.tick() => {
                if let Some(pose) = robot_pose(&app) {
                    let shift = Isometry2::translation(-f64::from(offset[0]), -f64::from(offset[1]));
                    let shown = planar(&(shift * pose), 0.0);
                    let message = set_transform("/meshcat/robot", transform(&shown)).encode();
                    if tx.send(Message::Binary(message.into())).await.is_err() {
                        break;
                    }
                }
            }
            incoming = rx.next() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
            _ = shutdown.changed() => break,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn msgpack_golden_bytes() {
        assert_eq!(Mp::map([("a", Mp::Int(1))]).encode(), [0x81, 0xa1, b'a', 0x01]);
        assert_eq!(Mp::Int(-1).encode(), [0xff]);
        assert_eq!(Mp::Int(300).encode(), [0xd3, 0, 0, 0, 0, 0, 0, 0x01, 0x2c]);
        assert_eq!(Mp::Float(4.5).encode(), [0xcb, 0x40, 0x12, 0, 0, 0, 0, 0, 0]);
        assert_eq!(Mp::Bool(true).encode(), [0xc3]);
        assert_eq!(Mp::Nil.encode(), [0xc0]);
        assert_eq!(Mp::Ext(0x17, vec![1, 2]).encode(), [0xc7, 2, 0x17, 1, 2]);
        let long = "x".repeat(40);
        assert_eq!(&Mp::Str(long).encode()[..2], &[0xd9, 40]);
        let many = Mp::Array(vec![Mp::Nil; 20]).encode();
        assert_eq!(&many[..3], &[0xdc, 0, 20]);
        let ext = Mp::Ext(0x17, vec![0; 70_000]).encode();
        assert_eq!(&ext[..6], &[0xc9, 0, 1, 0x11, 0x70, 0x17]);
    }

    #[test]
    fn a_point_cloud_is_a_three_js_object_with_a_float32_extension() {
        let bytes = point_cloud("/meshcat/p", &[1.0, 2.0, 3.0], &[0.5, 0.5, 0.5], 0.02).encode();
        // The positions' bytes travel as ext type 0x17 (Float32Array), little-endian.
        let needle: Vec<u8> = [1f32, 2.0, 3.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let at = bytes
            .windows(needle.len())
            .position(|w| w == needle.as_slice())
            .expect("positions");
        assert_eq!(&bytes[at - 3..at], &[0xc7, 12, 0x17]);
        for text in [
            "set_object",
            "/meshcat/p",
            "BufferGeometry",
            "PointsMaterial",
            "Points",
            "metadata",
        ] {
            assert!(bytes.windows(text.len()).any(|w| w == text.as_bytes()), "{text}");
        }
    }

    #[test]
    fn transforms_are_column_major() {
        let pose = Isometry2::new(nalgebra::Vector2::new(1.0, 2.0), std::f64::consts::FRAC_PI_2);
        let m = transform(&planar(&pose, 3.0));
        // The x axis turns into y; the translation is the last column.
        assert!((m[0]).abs() < 1e-12 && (m[1] - 1.0).abs() < 1e-12);
        assert_eq!(&m[12..], &[1.0, 2.0, 3.0, 1.0]);
    }
}
