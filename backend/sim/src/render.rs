//! The CPU renderer: RGB, metric depth and instance ids of a level pinhole camera, exactly.
//!
//! Every surface is an axis-aligned box face, the floor or the ceiling, and the camera is level, so
//! an image column is one vertical plane: per column the boxes it crosses are found once (a slab
//! test each, cut off at the first full-height wall), then each pixel takes the nearest of the
//! crossed boxes' faces (front, top or underside), the floor and the ceiling. Colours come from
//! [`crate::texture`]: pure functions of the surface's seed, kind and world position, so the same
//! point looks the same from every view (what a feature matcher needs).
//!
//! A mesh scene ([`Scene::mesh`]) is ray-cast instead, a column at a time for the same reason: the
//! mesh's BVH is walked once per column and each triangle crossing the column's plane is drawn into
//! the rows it covers ([`MeshGeometry::cast_column`]); each pixel's nearest triangle is then hit
//! exactly (both sides), coloured by its materials, vertex colours and textures. Its invisible
//! collision boxes are not drawn. Columns are split over a few threads.

use crate::mesh::{Column, ColumnScratch, MeshGeometry};
use crate::scene::{CEILING_INSTANCE, Category, FLOOR_INSTANCE, Scene};
use crate::texture::{LANES, Look, Texture};

/// The camera: image size, horizontal field of view and height above the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSpec {
    pub width: u32,
    pub height: u32,
    pub hfov_degrees: f32,
    /// Height of the optical centre above the floor (metres).
    pub mount_height: f32,
}

impl Default for CameraSpec {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            hfov_degrees: 120.0,
            mount_height: 0.4,
        }
    }
}

impl CameraSpec {
    /// Focal length in pixels (square pixels, principal point at the image centre).
    pub fn focal(&self) -> f32 {
        (self.width as f32 / 2.0) / (self.hfov_degrees.to_radians() / 2.0).tan()
    }

    pub fn principal_point(&self) -> [f32; 2] {
        [self.width as f32 / 2.0, self.height as f32 / 2.0]
    }
}

/// A pose on the floor: position (x, z) and heading. Forward is `(cos yaw, sin yaw)` in (x, z) and
/// right is `(−sin yaw, cos yaw)`, which with y up makes camera ← world a proper rotation.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose2 {
    pub x: f32,
    pub z: f32,
    pub yaw: f32,
}

impl Pose2 {
    pub fn forward(&self) -> [f32; 2] {
        [self.yaw.cos(), self.yaw.sin()]
    }

    pub fn right(&self) -> [f32; 2] {
        [-self.yaw.sin(), self.yaw.cos()]
    }

    pub fn position(&self) -> [f32; 2] {
        [self.x, self.z]
    }
}

/// The height of the optical centre of `camera` at `pose` in a scene with `mesh` (or none: a
/// procedural house's flat floor): its mount height above the floor under it.
pub fn eye_height(mesh: Option<&MeshGeometry>, pose: &Pose2, camera: &CameraSpec) -> f32 {
    floor_height(mesh, pose.position()) + camera.mount_height
}

/// The floor's height under a floor-plan point of a scene with `mesh`: 0 but where a mesh
/// scene's level is not flat ([`MeshGeometry::floor_height`]).
pub fn floor_height(mesh: Option<&MeshGeometry>, p: [f32; 2]) -> f32 {
    mesh.map_or(0.0, |m| m.floor_height(p))
}

/// A camera-frame point (x right, y down, z forward) of a camera at `pose`, to the world (x, y up, z).
pub fn camera_to_world(pose: &Pose2, mount_height: f32, p: &[f32; 3]) -> [f32; 3] {
    let (f, r) = (pose.forward(), pose.right());
    [
        pose.x + p[0] * r[0] + p[2] * f[0],
        mount_height - p[1],
        pose.z + p[0] * r[1] + p[2] * f[1],
    ]
}

/// The rigid transform taking camera coordinates at pose `from` to those at pose `to` (both
/// cameras level at the same height): `relative_camera_pose(to, from) * p` is
/// `world_to_camera(to, h, &camera_to_world(from, h, &p))`.
pub fn relative_camera_pose(to: &Pose2, from: &Pose2) -> nalgebra::Isometry3<f32> {
    let dot = |a: [f32; 2], b: [f32; 2]| a[0] * b[0] + a[1] * b[1];
    let (rf, ff, rt, ft) = (from.right(), from.forward(), to.right(), to.forward());
    let d = [from.x - to.x, from.z - to.z];
    // Height is kept; the horizontal axes turn by the difference of the headings.
    let m = nalgebra::Matrix3::new(
        dot(rf, rt),
        0.0,
        dot(ff, rt), //
        0.0,
        1.0,
        0.0, //
        dot(rf, ft),
        0.0,
        dot(ff, ft),
    );
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(dot(d, rt), 0.0, dot(d, ft)),
        // `m` is a rotation by construction; `from_matrix` would iterate (and can stall at a half turn).
        nalgebra::UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m)),
    )
}

/// The inverse of [`camera_to_world`].
pub fn world_to_camera(pose: &Pose2, mount_height: f32, w: &[f32; 3]) -> [f32; 3] {
    let (f, r) = (pose.forward(), pose.right());
    let (dx, dz) = (w[0] - pose.x, w[2] - pose.z);
    [dx * r[0] + dz * r[1], mount_height - w[1], dx * f[0] + dz * f[1]]
}

/// One rendered frame, row-major.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// RGB, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Metric depth along the optical axis (camera z), metres.
    pub depth: Vec<f32>,
    /// Instance id of the surface seen (0: nothing).
    pub instance: Vec<u32>,
    /// World height of the optical centre it was rendered from ([`Scene::eye_height`]): the
    /// camera's mount height above the floor under it.
    pub eye: f32,
}

impl Frame {
    /// The pointmap (camera frame) implied by the depth image.
    pub fn pointmap(&self, camera: &CameraSpec) -> mnav_core::Pointmap {
        let f = camera.focal();
        let [cx, cy] = camera.principal_point();
        let size = mnav_core::ImageSize::new(self.width, self.height);
        let points = self
            .depth
            .iter()
            .enumerate()
            .map(|(i, &z)| {
                if !(z.is_finite() && z > 0.0) {
                    return [f32::NAN; 3];
                }
                let (u, v) = ((i as u32 % self.width) as f32, (i as u32 / self.width) as f32);
                [(u + 0.5 - cx) / f * z, (v + 0.5 - cy) / f * z, z]
            })
            .collect();
        mnav_core::Pointmap::new(size, points).unwrap_or_else(|_| mnav_core::Pointmap::invalid(size))
    }
}

/// A box crossed by one image column.
#[derive(Debug, Clone, Copy)]
struct ColumnHit {
    t_in: f32,
    t_out: f32,
    /// Which footprint axis the ray entered through (0: an x face, 1: a z face).
    entry_axis: u8,
    index: u32,
}

/// What a pixel sees.
#[derive(Debug, Clone, Copy)]
struct Surface {
    t: f32,
    instance: u32,
    texture: u32,
    look: Look,
    /// Texture coordinates on the surface (metres).
    uv: [f32; 2],
    /// A box's side (uv is `[along, height]`) rather than a horizontal face.
    vertical: bool,
}

/// Draws the frames of one scene: the CPU [`Renderer`], or a GPU one (`mnav_gpu`) that uploaded the
/// scene once. Callers pass the scene the renderer was made for; a GPU renderer that fails draws
/// with the CPU from then on, which is why it is passed each time.
pub trait FrameRenderer: Send + std::fmt::Debug {
    /// Renders `scene` from a camera at `pose` into `frame` (resized as needed).
    fn render_frame(&mut self, scene: &Scene, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame);

    /// `cpu` or `gpu`: where the last frame was drawn.
    fn backend(&self) -> &'static str;
}

impl FrameRenderer for Renderer {
    fn render_frame(&mut self, scene: &Scene, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame) {
        self.render(scene, camera, pose, frame);
    }

    fn backend(&self) -> &'static str {
        "cpu"
    }
}

/// [`Renderer::render`]'s columns under `pulp`'s dispatch.
struct Columns<'a> {
    renderer: &'a mut Renderer,
    scene: &'a Scene,
    camera: &'a CameraSpec,
    pose: &'a Pose2,
    frame: &'a mut Frame,
}

impl pulp::WithSimd for Columns<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        self.renderer
            .render_columns(self.scene, self.camera, self.pose, self.frame);
    }
}

/// Renders scenes; keeps per-column scratch space between frames.
#[derive(Debug, Default)]
pub struct Renderer {
    hits: Vec<ColumnHit>,
    /// What each pixel of the current column sees, textured after the column is cast.
    column: Vec<Surface>,
}

impl Renderer {
    pub fn new() -> Self {
        Self::default()
    }

    /// Renders `scene` from a camera at `pose` into `frame` (resized as needed).
    pub fn render(&mut self, scene: &Scene, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame) {
        let (w, h) = (camera.width as usize, camera.height as usize);
        frame.width = camera.width;
        frame.height = camera.height;
        frame.rgb.resize(w * h * 3, 0);
        frame.depth.resize(w * h, 0.0);
        frame.instance.resize(w * h, 0);
        frame.eye = scene.eye_height(pose, camera);
        if let Some(mesh) = scene.mesh.as_deref() {
            render_mesh(mesh, camera, pose, frame);
            return;
        }
        // Compiled for the widest instruction set the CPU has: the textures of a column's runs of
        // one surface are computed eight pixels at a time (the same bits on every path).
        mnav_core::simd::SimdPath::current().dispatch(Columns {
            renderer: self,
            scene,
            camera,
            pose,
            frame,
        });
    }

    #[inline(always)]
    fn render_columns(&mut self, scene: &Scene, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame) {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let f = camera.focal();
        let [cx, cy] = camera.principal_point();
        let (fw, rt) = (pose.forward(), pose.right());
        let eye = frame.eye;
        let mut texture = Texture::new(scene.floor_texture, Look::of(scene.textures, Category::Floor));
        for u in 0..w {
            let a = (u as f32 + 0.5 - cx) / f;
            // Not normalised: the ray parameter t is then the camera depth z.
            let dir = [fw[0] + a * rt[0], fw[1] + a * rt[1]];
            self.collect_hits(scene, pose.position(), dir);
            let mut column = std::mem::take(&mut self.column);
            column.clear();
            for v in 0..h {
                let b = (v as f32 + 0.5 - cy) / f;
                let s = self.nearest_surface(scene, pose.position(), dir, eye, b);
                let i = v * w + u;
                frame.depth[i] = s.t;
                frame.instance[i] = s.instance;
                column.push(s);
            }
            // Runs of pixels on one surface, textured a vector of pixels at a time.
            let mut start = 0;
            while start < h {
                let first = column[start];
                let same = |s: &Surface| {
                    s.texture == first.texture && s.look == first.look && s.vertical == first.vertical
                };
                let end = start + column[start..].iter().take_while(|s| same(s)).count();
                if texture.seed() != first.texture || texture.look() != first.look {
                    texture = Texture::new(first.texture, first.look);
                }
                for chunk in (start..end).step_by(LANES) {
                    let n = LANES.min(end - chunk);
                    let (mut us, mut vs) = ([0f32; LANES], [0f32; LANES]);
                    for l in 0..LANES {
                        // Lanes past the run repeat its last pixel; their colours are dropped.
                        let s = &column[chunk + l.min(n - 1)];
                        (us[l], vs[l]) = (s.uv[0], s.uv[1]);
                    }
                    let colours = texture.rgb_lanes(us, vs, first.vertical);
                    for (l, rgb) in colours.iter().enumerate().take(n) {
                        let i = (chunk + l) * w + u;
                        frame.rgb[3 * i..3 * i + 3].copy_from_slice(rgb);
                    }
                }
                start = end;
            }
            self.column = column;
        }
    }

    /// Boxes crossed by the column's vertical plane, by entry distance, up to the first wall that
    /// spans floor to ceiling (nothing behind it can be seen).
    fn collect_hits(&mut self, scene: &Scene, origin: [f32; 2], dir: [f32; 2]) {
        self.hits.clear();
        let mut wall_at = f32::INFINITY;
        for (index, b) in scene.boxes.iter().enumerate() {
            let Some((t_in, t_out, entry_axis)) = slab(origin, dir, b.footprint.min, b.footprint.max) else {
                continue;
            };
            if t_in > wall_at {
                continue;
            }
            if b.y0 <= 0.0 && b.y1 >= scene.height && t_in > 0.0 {
                wall_at = wall_at.min(t_in);
            }
            self.hits.push(ColumnHit {
                t_in,
                t_out,
                entry_axis,
                index: index as u32,
            });
        }
        self.hits.retain(|h| h.t_in <= wall_at);
        self.hits.sort_unstable_by(|a, b| a.t_in.total_cmp(&b.t_in));
    }

    #[inline(always)]
    fn nearest_surface(&self, scene: &Scene, origin: [f32; 2], dir: [f32; 2], eye: f32, b: f32) -> Surface {
        // Floor or ceiling first; boxes can only come nearer.
        let mut best = if b > 0.0 {
            let t = eye / b;
            Surface {
                t,
                instance: FLOOR_INSTANCE,
                texture: scene.floor_texture,
                look: Look::of(scene.textures, Category::Floor),
                uv: at(origin, dir, t),
                vertical: false,
            }
        } else if b < 0.0 {
            let t = (scene.height - eye) / -b;
            Surface {
                t,
                instance: CEILING_INSTANCE,
                texture: scene.ceiling_texture,
                look: Look::of(scene.textures, Category::Ceiling),
                uv: at(origin, dir, t),
                vertical: false,
            }
        } else {
            Surface {
                t: f32::INFINITY,
                instance: 0,
                texture: 0,
                look: Look::Smooth,
                uv: [0.0; 2],
                vertical: false,
            }
        };
        for hit in &self.hits {
            if hit.t_in >= best.t {
                break;
            }
            let bx = &scene.boxes[hit.index as usize];
            let t_enter = hit.t_in.max(0.0);
            let y_enter = eye - b * t_enter;
            let (t, uv, vertical) = if hit.t_in > 0.0 && y_enter >= bx.y0 && y_enter <= bx.y1 {
                // The vertical face the ray entered through.
                let p = at(origin, dir, t_enter);
                let along = if hit.entry_axis == 0 { p[1] } else { p[0] };
                (t_enter, [along, y_enter], true)
            } else if y_enter > bx.y1 && b > 0.0 {
                let t = (eye - bx.y1) / b;
                if t > hit.t_out {
                    continue;
                }
                (t, at(origin, dir, t), false)
            } else if y_enter < bx.y0 && b < 0.0 {
                let t = (bx.y0 - eye) / -b;
                if t > hit.t_out {
                    continue;
                }
                (t, at(origin, dir, t), false)
            } else {
                continue;
            };
            if t < best.t && t > 0.0 {
                best = Surface {
                    t,
                    instance: bx.instance,
                    texture: bx.texture,
                    look: Look::of(scene.textures, bx.category),
                    uv,
                    vertical,
                };
            }
        }
        best
    }
}

/// Ray-casts every pixel of a mesh scene (see the module docs), a column at a time
/// ([`MeshGeometry::cast_column`]); no hit gives depth +inf, instance 0 and black.
fn render_mesh(mesh: &MeshGeometry, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    if w == 0 || h == 0 {
        return;
    }
    let f = camera.focal();
    let [cx, cy] = camera.principal_point();
    let (fw, rt) = (pose.forward(), pose.right());
    let origin = [pose.x, frame.eye, pose.z];
    // Columns `first..first + count` into column-major buffers (depth, instance, rgb).
    let columns = |first: usize, depth: &mut [f32], instance: &mut [u32], rgb: &mut [u8]| {
        let mut scratch = ColumnScratch::default();
        let mut hits = vec![None; h];
        for (c, ((d, id), px)) in depth
            .chunks_mut(h)
            .zip(instance.chunks_mut(h))
            .zip(rgb.chunks_mut(3 * h))
            .enumerate()
        {
            let a = ((first + c) as f32 + 0.5 - cx) / f;
            // Camera ray (a, b, 1) in the world; its parameter t is the camera depth z.
            let dir_xz = [fw[0] + a * rt[0], fw[1] + a * rt[1]];
            let column = Column {
                origin,
                dir_xz,
                b0: (0.5 - cy) / f,
                db: 1.0 / f,
                t_min: 1e-4,
            };
            mesh.cast_column(&column, &mut hits, &mut scratch);
            for (r, hit) in hits.iter().enumerate() {
                match hit {
                    Some(hit) => {
                        d[r] = hit.t;
                        id[r] = mesh.triangles()[hit.triangle as usize].instance;
                        px[3 * r..3 * r + 3].copy_from_slice(&mesh.shade(hit));
                    }
                    None => {
                        d[r] = f32::INFINITY;
                        id[r] = 0;
                        px[3 * r..3 * r + 3].fill(0);
                    }
                }
            }
        }
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(8);
    let band = w.div_ceil(threads).max(1);
    let mut depth = vec![0.0f32; w * h];
    let mut instance = vec![0u32; w * h];
    let mut rgb = vec![0u8; 3 * w * h];
    if threads <= 1 || mesh.triangles().len() < 256 {
        columns(0, &mut depth, &mut instance, &mut rgb);
    } else {
        std::thread::scope(|s| {
            let chunks = depth
                .chunks_mut(h * band)
                .zip(instance.chunks_mut(h * band))
                .zip(rgb.chunks_mut(3 * h * band));
            for (i, ((depth, instance), rgb)) in chunks.enumerate() {
                let columns = &columns;
                s.spawn(move || columns(i * band, depth, instance, rgb));
            }
        });
    }
    // Column-major to the frame's row-major layout.
    for u in 0..w {
        for v in 0..h {
            let (from, to) = (u * h + v, v * w + u);
            frame.depth[to] = depth[from];
            frame.instance[to] = instance[from];
            frame.rgb[3 * to..3 * to + 3].copy_from_slice(&rgb[3 * from..3 * from + 3]);
        }
    }
}

#[inline]
fn at(origin: [f32; 2], dir: [f32; 2], t: f32) -> [f32; 2] {
    [origin[0] + dir[0] * t, origin[1] + dir[1] * t]
}

/// Entry and exit parameters of a 2D ray through a rectangle (exit > 0), and the entry axis.
fn slab(origin: [f32; 2], dir: [f32; 2], lo: [f32; 2], hi: [f32; 2]) -> Option<(f32, f32, u8)> {
    let mut t0 = f32::NEG_INFINITY;
    let mut t1 = f32::INFINITY;
    let mut axis = 0u8;
    for k in 0..2 {
        if dir[k].abs() < 1e-12 {
            if origin[k] < lo[k] || origin[k] > hi[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / dir[k];
        let (a, b) = ((lo[k] - origin[k]) * inv, (hi[k] - origin[k]) * inv);
        let (near, far) = if a < b { (a, b) } else { (b, a) };
        if near > t0 {
            t0 = near;
            axis = k as u8;
        }
        t1 = t1.min(far);
    }
    (t0 <= t1 && t1 > 0.0).then_some((t0, t1, axis))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_relative_camera_pose_carries_points_between_the_two_cameras() {
        let (a, b) = (
            Pose2 {
                x: 1.0,
                z: 2.0,
                yaw: 0.3,
            },
            Pose2 {
                x: 2.5,
                z: 1.0,
                yaw: 2.9,
            },
        );
        let t = relative_camera_pose(&b, &a);
        for p in [[0.3f32, -0.2, 4.0], [-2.0, 0.5, 1.0], [0.0, 0.0, 0.0]] {
            let want = world_to_camera(&b, 0.8, &camera_to_world(&a, 0.8, &p));
            let got = t * nalgebra::Point3::from(p);
            assert!(
                (got - nalgebra::Point3::from(want)).norm() < 1e-5,
                "{got:?} vs {want:?}"
            );
        }
        // A half turn, where an iterative fit could stall.
        let back = Pose2 {
            yaw: a.yaw + std::f32::consts::PI,
            ..a
        };
        let p = [0.5f32, 0.1, 2.0];
        let want = world_to_camera(&back, 0.8, &camera_to_world(&a, 0.8, &p));
        let got = relative_camera_pose(&back, &a) * nalgebra::Point3::from(p);
        assert!(
            (got - nalgebra::Point3::from(want)).norm() < 1e-5,
            "{got:?} vs {want:?}"
        );
        let same = relative_camera_pose(&a, &a);
        assert!(same.translation.vector.norm() < 1e-6 && same.rotation.angle() < 1e-4);
    }
    use crate::house::{HouseSize, procedural_house};
    use crate::scene::{Category, Rect, SceneBox};

    fn empty_room() -> Scene {
        Scene {
            name: "box".into(),
            bounds: Rect::new(0.0, 0.0, 10.0, 8.0),
            height: 3.0,
            boxes: vec![
                SceneBox {
                    footprint: Rect::new(-0.1, -0.1, 10.1, 0.0),
                    y0: 0.0,
                    y1: 3.0,
                    instance: 3,
                    category: Category::Wall,
                    texture: 1,
                },
                SceneBox {
                    footprint: Rect::new(-0.1, 8.0, 10.1, 8.1),
                    y0: 0.0,
                    y1: 3.0,
                    instance: 4,
                    category: Category::Wall,
                    texture: 2,
                },
                SceneBox {
                    footprint: Rect::new(-0.1, 0.0, 0.0, 8.0),
                    y0: 0.0,
                    y1: 3.0,
                    instance: 5,
                    category: Category::Wall,
                    texture: 3,
                },
                SceneBox {
                    footprint: Rect::new(10.0, 0.0, 10.1, 8.0),
                    y0: 0.0,
                    y1: 3.0,
                    instance: 6,
                    category: Category::Wall,
                    texture: 4,
                },
                // A low box (top visible from 0.4 m? no: 0.3 m high, below the eye) and a table-like box.
                SceneBox {
                    footprint: Rect::new(6.0, 3.0, 7.0, 5.0),
                    y0: 0.0,
                    y1: 0.3,
                    instance: 7,
                    category: Category::Bin,
                    texture: 5,
                },
                SceneBox {
                    footprint: Rect::new(3.0, 0.5, 4.0, 1.5),
                    y0: 0.0,
                    y1: 0.75,
                    instance: 8,
                    category: Category::Table,
                    texture: 6,
                },
            ],
            rooms: vec![],
            doors: vec![],
            floor_texture: 9,
            ceiling_texture: 10,
            textures: crate::texture::TextureStyle::default(),
            mesh: None,
            collision: Vec::new(),
        }
    }

    /// Brute-force ray cast of one pixel against every face, as the reference.
    fn reference_depth(scene: &Scene, cam: &CameraSpec, pose: &Pose2, u: u32, v: u32) -> (f32, u32) {
        let f = cam.focal();
        let [cx, cy] = cam.principal_point();
        let ray_cam = [(u as f32 + 0.5 - cx) / f, (v as f32 + 0.5 - cy) / f, 1.0];
        let o = [pose.x, cam.mount_height, pose.z];
        let end = camera_to_world(pose, cam.mount_height, &ray_cam);
        let d = [end[0] - o[0], end[1] - o[1], end[2] - o[2]];
        let mut best = (f32::INFINITY, 0);
        if d[1] < 0.0 {
            best = (o[1] / -d[1], FLOOR_INSTANCE);
        } else if d[1] > 0.0 {
            best = ((scene.height - o[1]) / d[1], CEILING_INSTANCE);
        }
        for bx in &scene.boxes {
            let lo = [bx.footprint.min[0], bx.y0, bx.footprint.min[1]];
            let hi = [bx.footprint.max[0], bx.y1, bx.footprint.max[1]];
            let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
            let mut hit = true;
            for k in 0..3 {
                if d[k].abs() < 1e-12 {
                    if o[k] < lo[k] || o[k] > hi[k] {
                        hit = false;
                    }
                    continue;
                }
                let (a, b) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
            if hit && t0 <= t1 && t0 > 0.0 && t0 < best.0 {
                best = (t0, bx.instance);
            }
        }
        best
    }

    #[test]
    fn depth_matches_a_brute_force_ray_caster() {
        let cam = CameraSpec {
            width: 64,
            height: 48,
            ..CameraSpec::default()
        };
        let mut renderer = Renderer::new();
        let mut frame = Frame::default();
        let scenes = [
            empty_room(),
            procedural_house(3, HouseSize::Small),
            procedural_house(8, HouseSize::Medium),
        ];
        let mut rendered = 0;
        for scene in &scenes {
            let poses = [
                Pose2 {
                    x: 2.0,
                    z: 4.0,
                    yaw: 0.3,
                },
                Pose2 {
                    x: 5.0,
                    z: 2.0,
                    yaw: -2.0,
                },
                Pose2 {
                    x: 1.3,
                    z: 1.7,
                    yaw: 1.2,
                },
            ];
            for pose in poses.iter().filter(|p| scene.is_free(p.position(), 0.2, 0.5)) {
                renderer.render(scene, &cam, pose, &mut frame);
                rendered += 1;
                for v in 0..48 {
                    for u in 0..64 {
                        let i = (v * 64 + u) as usize;
                        let (t, id) = reference_depth(scene, &cam, pose, u, v);
                        assert!(
                            (frame.depth[i] - t).abs() <= 1e-3 * t.max(1.0),
                            "pixel ({u},{v}): {} vs {t}",
                            frame.depth[i]
                        );
                        if (frame.depth[i] - t).abs() < 1e-4 {
                            // Ties at box edges may pick either box; elsewhere the instance agrees.
                            assert_eq!(frame.instance[i], id, "pixel ({u},{v})");
                        }
                    }
                }
            }
        }
        assert!(rendered >= 5, "only {rendered} poses were free");
    }

    #[test]
    fn pointmap_round_trips_through_the_world() {
        let scene = procedural_house(5, HouseSize::Small);
        let cam = CameraSpec {
            width: 80,
            height: 60,
            ..CameraSpec::default()
        };
        let pose = (0..200)
            .map(|i| Pose2 {
                x: 1.0 + (i % 20) as f32 * 0.3,
                z: 1.0 + (i / 20) as f32 * 0.8,
                yaw: i as f32,
            })
            .find(|p| scene.is_free(p.position(), 0.2, 0.5))
            .unwrap();
        let mut frame = Frame::default();
        Renderer::new().render(&scene, &cam, &pose, &mut frame);
        let pm = frame.pointmap(&cam);
        for p in pm.points() {
            let w = camera_to_world(&pose, cam.mount_height, p);
            let back = world_to_camera(&pose, cam.mount_height, &w);
            for k in 0..3 {
                assert!((back[k] - p[k]).abs() < 1e-3);
            }
            assert!(
                w[1] >= -1e-3 && w[1] <= scene.height + 1e-3,
                "points stay between floor and ceiling"
            );
        }
    }
}
