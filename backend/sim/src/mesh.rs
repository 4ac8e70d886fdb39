//! Scene import from mesh files: OBJ (with its MTL) and glTF 2.0 (`.gltf` with external or embedded
//! buffers and images, or a binary `.glb`).
//!
//! Every OBJ object or group (by name) and every glTF node with a mesh becomes one object instance
//! (ids from 3 upward; 1 and 2 stay the procedural floor and ceiling), with a [`Category`] guessed from
//! its name. A mesh with no groups (or one) is split into instances by material and connected
//! component ([`crate::split`]). Colours are the material's diffuse colour (`Kd`, `baseColorFactor`) times per-vertex
//! colours (OBJ `v x y z r g b`, glTF `COLOR_0`) times a diffuse texture (`map_Kd`,
//! `baseColorTexture`, sampled bilinearly with wrap-around).
//!
//! Frames: the file's units times [`MeshOptions::scale`] are metres. A Y-up file is used as is; a Z-up
//! file (Blender, 3ds Max, most scans) is turned by the proper rotation `(x, y, z) → (x, z, −y)`
//! (−90° about x, what Blender's glTF exporter does), so right-handedness is kept. The result is then
//! shifted so the floor plan's min corner is (0, 0).
//!
//! Floors: the walkable space is found from the geometry ([`crate::walkable`]: a height field,
//! obstacles between [`PROXY_LOW`] and [`PROXY_HIGH`] above the local floor, regions joined within a
//! few centimetres of climb). Its storeys are the levels; `level` picks one (default: the largest),
//! whose floor becomes y = 0 (the camera stands at its mount height above it) and whose region
//! becomes the scene's bounds. Cells of those bounds outside the region are merged into rectangles
//! that become invisible [`SceneBox`]es in [`Scene::collision`], so robot collisions, geodesics,
//! start and goal sampling and the floor plan work unchanged. Objects of other storeys are not goals
//! ([`MeshInstance::stands_on_floor`]). A mesh with no room-sized floor is refused with what was
//! found (and a hint when it looks as if lying on its side or at the wrong scale).
//!
//! ```no_run
//! use mnav_sim::mesh::{MeshOptions, UpAxis, load_mesh_scene};
//!
//! let options = MeshOptions { up: UpAxis::Z, scale: 0.01, level: None }; // a Z-up file in centimetres
//! let scene = load_mesh_scene(std::path::Path::new("flat.obj"), &options)?;
//! assert!(scene.mesh.is_some());
//! # Ok::<(), mnav_sim::SimError>(())
//! ```

use std::cell::RefCell;
use std::collections::HashMap;
use std::fmt;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::SimError;
use crate::scene::{Category, Rect, Room, Scene, SceneBox};
use crate::walkable::{FloorMap, HeightField, WalkConfig};

/// Lowest height above the floor (metres) of geometry that blocks the robot.
pub const PROXY_LOW: f32 = 0.05;
/// Highest height above the floor (metres) of geometry that blocks the robot.
pub const PROXY_HIGH: f32 = 1.0;
/// First instance id given to a mesh group (1 and 2 are the floor and ceiling of procedural scenes).
pub const FIRST_MESH_INSTANCE: u32 = 3;

/// Which file axis points up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum UpAxis {
    #[default]
    Y,
    Z,
}

/// How to read a mesh file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshOptions {
    pub up: UpAxis,
    /// Metres per file unit (1.0: the file is in metres; 0.01: centimetres).
    pub scale: f32,
    /// Which storey (numbered from 0, the lowest; [`crate::walkable::HeightField::levels`]);
    /// `None`: the largest.
    pub level: Option<usize>,
}

impl Default for MeshOptions {
    fn default() -> Self {
        Self {
            up: UpAxis::Y,
            scale: 1.0,
            level: None,
        }
    }
}

/// Only finite positive scales are accepted by [`load_mesh_scene`] and `SceneSource`'s parser, so
/// equality is an equivalence on every value that is used.
impl Eq for MeshOptions {}

/// A decoded RGB texture, row-major, row 0 at the top (v = 0).
#[derive(Clone, PartialEq)]
pub struct MeshTexture {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl fmt::Debug for MeshTexture {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "MeshTexture({}x{})", self.width, self.height)
    }
}

impl MeshTexture {
    /// Bilinear sample at `uv` (wrapping around), as RGB in [0, 1].
    pub fn sample(&self, uv: [f32; 2]) -> [f32; 3] {
        let (w, h) = (self.width as usize, self.height as usize);
        if w == 0 || h == 0 || self.rgb.len() < w * h * 3 {
            return [1.0; 3];
        }
        let x = (uv[0] - floor(uv[0])) * w as f32 - 0.5;
        let y = (uv[1] - floor(uv[1])) * h as f32 - 0.5;
        let (x0, y0) = (floor(x), floor(y));
        let (fx, fy) = (x - x0, y - y0);
        // x0 lies in -1..=w-1, so each neighbour wraps at most once (no integer division).
        let wrap = |i: i64, n: usize| {
            if i < 0 {
                n - 1
            } else if i as usize >= n {
                i as usize - n
            } else {
                i as usize
            }
        };
        let (i0, i1) = (wrap(x0 as i64, w), wrap(x0 as i64 + 1, w));
        let (j0, j1) = (wrap(y0 as i64, h), wrap(y0 as i64 + 1, h));
        let texel = |i: usize, j: usize| {
            let k = (j * w + i) * 3;
            [
                f32::from(self.rgb[k]),
                f32::from(self.rgb[k + 1]),
                f32::from(self.rgb[k + 2]),
            ]
        };
        let (a, b, c, d) = (texel(i0, j0), texel(i1, j0), texel(i0, j1), texel(i1, j1));
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bottom = c[k] + (d[k] - c[k]) * fx;
            out[k] = (top + (bottom - top) * fy) / 255.0;
        }
        out
    }
}

/// `floor` without a libm call (the default x86-64 target has no SSE4.1 `roundss`); exact for
/// |x| < 2^62, which texture coordinates are.
#[inline]
fn floor(x: f32) -> f32 {
    let t = x as i64 as f32;
    if x < t { t - 1.0 } else { t }
}

/// One mesh group: an object instance.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshInstance {
    pub id: u32,
    pub name: String,
    pub category: Category,
    /// World-frame bounding box of the instance's triangles.
    pub min: [f32; 3],
    pub max: [f32; 3],
}

/// How far below the scene's floor an object's bottom may lie and still stand on it (metres): a
/// floor's own slab, a sunken rug.
pub const ON_FLOOR_BELOW: f32 = 0.3;

impl MeshInstance {
    /// Whether the instance stands on the scene's floor (its bottom from [`ON_FLOOR_BELOW`] under
    /// it to [`PROXY_HIGH`] above it): objects of other storeys are not goals.
    pub fn stands_on_floor(&self) -> bool {
        self.min[1] > -ON_FLOOR_BELOW && self.min[1] < PROXY_HIGH
    }
}

/// A triangle with its shading: per-vertex colour (RGB in [0, 1], display space), per-vertex texture
/// coordinates and the texture they index, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshTriangle {
    pub positions: [[f32; 3]; 3],
    pub colours: [[f32; 3]; 3],
    pub uvs: [[f32; 2]; 3],
    pub texture: Option<u32>,
    pub instance: u32,
}

/// A nearest ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshHit {
    /// Ray parameter (in units of the ray direction's length).
    pub t: f32,
    /// Index into [`MeshGeometry::triangles`].
    pub triangle: u32,
    /// Barycentric weights of vertices 1 and 2.
    pub bary: [f32; 2],
}

/// Precomputed Möller–Trumbore data of a triangle.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TriEdges {
    v0: [f32; 3],
    e1: [f32; 3],
    e2: [f32; 3],
}

/// A BVH node: a leaf holds `count` triangles from `start`; an inner node (count 0) has its left child
/// right after it and its right child at `start`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct BvhNode {
    min: [f32; 3],
    max: [f32; 3],
    start: u32,
    count: u32,
}

/// Triangles of an imported scene (world frame) with a bounding-volume hierarchy for ray casts.
#[derive(Clone, PartialEq)]
pub struct MeshGeometry {
    triangles: Vec<MeshTriangle>,
    edges: Vec<TriEdges>,
    nodes: Vec<BvhNode>,
    textures: Vec<MeshTexture>,
    instances: Vec<MeshInstance>,
    /// The file's point (scaled, Y up) that became the scene's origin.
    file_origin: [f32; 3],
    /// The chosen level's floor heights where it is not one flat floor (ramps, raised parts).
    floor: Option<FloorMap>,
}

impl fmt::Debug for MeshGeometry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MeshGeometry")
            .field("triangles", &self.triangles.len())
            .field("bvh_nodes", &self.nodes.len())
            .field("textures", &self.textures)
            .field("instances", &self.instances.len())
            .finish()
    }
}

const LEAF_SIZE: usize = 4;
const BINS: usize = 12;
const MAX_DEPTH: usize = 48;

impl MeshGeometry {
    /// Builds the BVH (binned surface-area heuristic); triangles are reordered into its leaves.
    pub fn new(
        triangles: Vec<MeshTriangle>,
        textures: Vec<MeshTexture>,
        instances: Vec<MeshInstance>,
    ) -> Self {
        let centroids: Vec<[f32; 3]> = triangles
            .iter()
            .map(|t| {
                let p = &t.positions;
                [0, 1, 2].map(|k| (p[0][k] + p[1][k] + p[2][k]) / 3.0)
            })
            .collect();
        let mut order: Vec<u32> = (0..triangles.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * triangles.len() / LEAF_SIZE + 1);
        if !triangles.is_empty() {
            build_node(&triangles, &centroids, &mut order, 0, 0, &mut nodes);
        }
        let triangles: Vec<MeshTriangle> = order.iter().map(|&i| triangles[i as usize]).collect();
        let edges = triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.positions;
                TriEdges {
                    v0: a,
                    e1: sub3(b, a),
                    e2: sub3(c, a),
                }
            })
            .collect();
        Self {
            triangles,
            edges,
            nodes,
            textures,
            instances,
            file_origin: [0.0; 3],
            floor: None,
        }
    }

    pub fn triangles(&self) -> &[MeshTriangle] {
        &self.triangles
    }

    pub fn textures(&self) -> &[MeshTexture] {
        &self.textures
    }

    pub fn instances(&self) -> &[MeshInstance] {
        &self.instances
    }

    /// The file's point (in metres, turned Y up) that is the scene's origin: the loader moves the
    /// floor plan's min corner to x = z = 0 and the chosen level's floor to y = 0.
    pub fn file_origin(&self) -> [f32; 3] {
        self.file_origin
    }

    /// The height of the chosen level's floor at a floor-plan point (0 where the level is flat, and
    /// off its walkable region).
    pub fn floor_height(&self, p: [f32; 2]) -> f32 {
        self.floor.as_ref().and_then(|f| f.height_at(p)).unwrap_or(0.0)
    }

    /// The nearest triangle the ray `origin + t·dir` hits with `t_min < t < t_max` (both sides count).
    pub fn intersect(&self, origin: [f32; 3], dir: [f32; 3], t_min: f32, t_max: f32) -> Option<MeshHit> {
        let root = self.nodes.first()?;
        let inv = dir.map(|d| 1.0 / d);
        let mut best: Option<MeshHit> = None;
        let mut t_best = t_max;
        if box_entry(root, origin, inv, t_best) == f32::INFINITY {
            return None;
        }
        let mut stack = [0u32; 64];
        let mut depth = 0usize;
        let mut index = 0u32;
        loop {
            let node = &self.nodes[index as usize];
            if node.count > 0 {
                let start = node.start as usize;
                for (k, e) in self.edges[start..start + node.count as usize].iter().enumerate() {
                    if let Some((t, b1, b2)) = moller_trumbore(e, origin, dir)
                        && t > t_min
                        && t < t_best
                    {
                        t_best = t;
                        best = Some(MeshHit {
                            t,
                            triangle: (start + k) as u32,
                            bary: [b1, b2],
                        });
                    }
                }
            } else {
                let (left, right) = (index + 1, node.start);
                let tl = box_entry(&self.nodes[left as usize], origin, inv, t_best);
                let tr = box_entry(&self.nodes[right as usize], origin, inv, t_best);
                let (near, far, t_near, t_far) = if tl <= tr {
                    (left, right, tl, tr)
                } else {
                    (right, left, tr, tl)
                };
                if t_near < f32::INFINITY {
                    if t_far < f32::INFINITY {
                        stack[depth] = far;
                        depth += 1;
                    }
                    index = near;
                    continue;
                }
            }
            // Pop the next node still nearer than the best hit.
            loop {
                if depth == 0 {
                    return best;
                }
                depth -= 1;
                let candidate = stack[depth];
                if box_entry(&self.nodes[candidate as usize], origin, inv, t_best) < f32::INFINITY {
                    index = candidate;
                    break;
                }
            }
        }
    }

    /// The nearest hits of one image column's rays ([`Column`]), all of which lie in one vertical
    /// plane. The BVH is walked once for the whole column, near boxes first,
    /// skipping boxes behind what every row they could reach already sees; each triangle crossing
    /// the plane is a segment there, drawn into the rows it covers with a depth test. The winner
    /// of each row is then hit exactly as [`MeshGeometry::intersect`] would (the same Möller–Trumbore
    /// test); a row whose winner that test misses, or an empty row beside a hit (a crack between
    /// triangles), is cast with [`MeshGeometry::intersect`] itself.
    pub fn cast_column(&self, column: &Column, hits: &mut [Option<MeshHit>], scratch: &mut ColumnScratch) {
        let Column {
            origin,
            dir_xz,
            b0,
            db,
            t_min,
        } = *column;
        let n = hits.len();
        hits.fill(None);
        if n == 0 || self.nodes.is_empty() {
            return;
        }
        let h = origin[1];
        let (ox, oz) = (origin[0], origin[2]);
        let (dx, dz) = (dir_xz[0], dir_xz[1]);
        let len2 = dx * dx + dz * dz;
        if len2 <= 0.0 {
            for (r, hit) in hits.iter_mut().enumerate() {
                *hit = self.intersect(origin, [dx, -(b0 + r as f32 * db), dz], t_min, f32::INFINITY);
            }
            return;
        }
        let depth = &mut scratch.depth;
        let winner = &mut scratch.winner;
        let block_far = &mut scratch.block_far;
        depth.clear();
        depth.resize(n, f32::INFINITY);
        winner.clear();
        winner.resize(n, u32::MAX);
        let blocks = n.div_ceil(COLUMN_BLOCK);
        block_far.clear();
        block_far.resize(blocks, f32::INFINITY);
        let inv = [1.0 / dx, 1.0 / dz];
        let row_of = |b: f32| (b - b0) / db;
        // Rows a (t, y) rectangle of the plane can reach.
        let rows_of_rect = |te: f32, tx: f32, ylo: f32, yhi: f32| -> Option<(usize, usize)> {
            let te = te.max(t_min);
            let lo_b = (h - yhi) / if h - yhi >= 0.0 { tx } else { te };
            let hi_b = (h - ylo) / if h - ylo >= 0.0 { te } else { tx };
            let (r0, r1) = (row_of(lo_b) - ROW_SLACK, row_of(hi_b) + ROW_SLACK);
            if r1 < 0.0 || r0 > (n - 1) as f32 || r0.is_nan() || r1.is_nan() {
                return None;
            }
            Some((
                r0.max(0.0).ceil() as usize,
                (r1.min((n - 1) as f32)).floor() as usize,
            ))
        };
        // Where the column enters a node's box, if a row it can reach still sees farther.
        let node_entry = |node: &BvhNode, block_far: &[f32]| -> Option<f32> {
            let (mut t0, mut t1) = (t_min, f32::INFINITY);
            for (k, (o, i)) in [(ox, inv[0]), (oz, inv[1])].into_iter().enumerate() {
                let axis = 2 * k;
                let a = (node.min[axis] - o) * i;
                let b = (node.max[axis] - o) * i;
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
            if t0 > t1 {
                return None;
            }
            let (r0, r1) = rows_of_rect(t0, t1, node.min[1], node.max[1])?;
            if r0 > r1 {
                return None;
            }
            let visible = (r0 / COLUMN_BLOCK..=r1 / COLUMN_BLOCK).any(|k| block_far[k] > t0);
            visible.then_some(t0)
        };
        let mut stack: Vec<u32> = std::mem::take(&mut scratch.stack);
        stack.clear();
        if node_entry(&self.nodes[0], block_far).is_some() {
            stack.push(0);
        }
        while let Some(index) = stack.pop() {
            // Boxes pushed earlier may be hidden by now.
            let node = &self.nodes[index as usize];
            if index != 0 && node_entry(node, block_far).is_none() {
                continue;
            }
            if node.count == 0 {
                let (left, right) = (index + 1, node.start);
                let l = node_entry(&self.nodes[left as usize], block_far);
                let r = node_entry(&self.nodes[right as usize], block_far);
                match (l, r) {
                    (Some(a), Some(b)) => {
                        // The nearer box is popped first.
                        if a <= b {
                            stack.extend([right, left]);
                        } else {
                            stack.extend([left, right]);
                        }
                    }
                    (Some(_), None) => stack.push(left),
                    (None, Some(_)) => stack.push(right),
                    (None, None) => {}
                }
                continue;
            }
            let start = node.start as usize;
            let mut touched = (usize::MAX, 0usize);
            for k in start..start + node.count as usize {
                let p = &self.triangles[k].positions;
                // Signed distances of the vertices to the plane (2D cross products).
                let d = p.map(|v| (v[0] - ox) * dz - (v[2] - oz) * dx);
                let mut points: [(f32, f32); 3] = [(0.0, 0.0); 3];
                let mut m = 0;
                for e in 0..3 {
                    let (a, b) = (e, (e + 1) % 3);
                    if d[a] == 0.0 {
                        points[m.min(2)] = (((p[a][0] - ox) * dx + (p[a][2] - oz) * dz) / len2, p[a][1]);
                        m += 1;
                    } else if (d[a] < 0.0) != (d[b] < 0.0) && d[b] != 0.0 {
                        let s = d[a] / (d[a] - d[b]);
                        let q = [0, 1, 2].map(|c| p[a][c] + s * (p[b][c] - p[a][c]));
                        points[m.min(2)] = (((q[0] - ox) * dx + (q[2] - oz) * dz) / len2, q[1]);
                        m += 1;
                    }
                }
                if m < 2 {
                    continue;
                }
                let ((mut t0, mut y0), (mut t1, mut y1)) = (points[0], points[1]);
                if t0 < t_min && t1 < t_min {
                    continue;
                }
                // Clip the segment to t >= t_min.
                if t0 < t_min || t1 < t_min {
                    let s = (t_min - t0) / (t1 - t0);
                    let y = y0 + s * (y1 - y0);
                    if t0 < t_min {
                        (t0, y0) = (t_min, y);
                    } else {
                        (t1, y1) = (t_min, y);
                    }
                }
                let (ra, rb) = (row_of((h - y0) / t0), row_of((h - y1) / t1));
                let (lo, hi) = (ra.min(rb) - ROW_SLACK, ra.max(rb) + ROW_SLACK);
                if hi < 0.0 || lo > (n - 1) as f32 {
                    continue;
                }
                let (r0, r1) = (
                    lo.max(0.0).ceil() as usize,
                    hi.min((n - 1) as f32).floor() as usize,
                );
                let (dt, dy) = (t1 - t0, y1 - y0);
                for r in r0..=r1 {
                    let b = b0 + r as f32 * db;
                    let denominator = dy + b * dt;
                    let t = if denominator.abs() < 1e-12 {
                        t0.min(t1)
                    } else {
                        t0 + (h - y0 - b * t0) / denominator * dt
                    };
                    if t > t_min && t < depth[r] {
                        depth[r] = t;
                        winner[r] = k as u32;
                        touched = (touched.0.min(r), touched.1.max(r));
                    }
                }
            }
            if touched.0 <= touched.1 {
                for k in touched.0 / COLUMN_BLOCK..=touched.1 / COLUMN_BLOCK {
                    let rows = k * COLUMN_BLOCK..((k + 1) * COLUMN_BLOCK).min(n);
                    block_far[k] = depth[rows].iter().fold(0.0f32, |m, &t| m.max(t));
                }
            }
        }
        scratch.stack = stack;
        for r in 0..n {
            let dir = [dx, -(b0 + r as f32 * db), dz];
            let k = winner[r];
            let exact = (k != u32::MAX)
                .then(|| moller_trumbore(&self.edges[k as usize], origin, dir))
                .flatten()
                .filter(|&(t, _, _)| t > t_min)
                .map(|(t, b1, b2)| MeshHit {
                    t,
                    triangle: k,
                    bary: [b1, b2],
                });
            let beside_a_hit =
                (r > 0 && winner[r - 1] != u32::MAX) || (r + 1 < n && winner[r + 1] != u32::MAX);
            hits[r] = match exact {
                Some(hit) => Some(hit),
                None if k != u32::MAX || beside_a_hit => self.intersect(origin, dir, t_min, f32::INFINITY),
                None => None,
            };
        }
    }

    /// The colour of a hit (RGB bytes): vertex colours times the texture, interpolated.
    pub fn shade(&self, hit: &MeshHit) -> [u8; 3] {
        let Some(tri) = self.triangles.get(hit.triangle as usize) else {
            return [0; 3];
        };
        let [b1, b2] = hit.bary;
        let b0 = 1.0 - b1 - b2;
        let mut colour = [0.0f32; 3];
        for k in 0..3 {
            colour[k] = b0 * tri.colours[0][k] + b1 * tri.colours[1][k] + b2 * tri.colours[2][k];
        }
        if let Some(texture) = tri.texture.and_then(|i| self.textures.get(i as usize)) {
            let uv = [0, 1].map(|k| b0 * tri.uvs[0][k] + b1 * tri.uvs[1][k] + b2 * tri.uvs[2][k]);
            let texel = texture.sample(uv);
            for k in 0..3 {
                colour[k] *= texel[k];
            }
        }
        colour.map(|c| (c * 255.0 + 0.5).clamp(0.0, 255.0) as u8)
    }
}

fn sub3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot3(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// A triangle's normal `(v1 − v0) × (v2 − v0)`, its length twice the area.
pub(crate) fn triangle_normal(t: &[[f32; 3]; 3]) -> [f32; 3] {
    cross3(sub3(t[1], t[0]), sub3(t[2], t[0]))
}

fn cross3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Rows of a column whose deepest hit is kept together, to skip hidden BVH boxes.
const COLUMN_BLOCK: usize = 8;
/// Rows (fractions of a row) a segment or box is widened by when its rows are found.
const ROW_SLACK: f32 = 1e-3;

/// The rays of one image column: from `origin` along `[dir_xz[0], -b, dir_xz[1]]` for
/// `b = b0 + r · db`, row `r` from 0; hits nearer than `t_min` (in units of the direction) are
/// ignored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Column {
    pub origin: [f32; 3],
    pub dir_xz: [f32; 2],
    pub b0: f32,
    pub db: f32,
    pub t_min: f32,
}

/// Buffers [`MeshGeometry::cast_column`] reuses between columns.
#[derive(Debug, Default, Clone)]
pub struct ColumnScratch {
    depth: Vec<f32>,
    winner: Vec<u32>,
    block_far: Vec<f32>,
    stack: Vec<u32>,
}

/// Barycentric slack so that rays through a shared edge hit at least one of its triangles.
const BARY_SLACK: f32 = 1e-6;
/// Padding of BVH boxes (metres), for the same reason at box faces.
const BOX_PAD: f32 = 1e-4;

/// Ray–triangle intersection (Möller–Trumbore): `(t, b1, b2)`.
#[inline]
fn moller_trumbore(e: &TriEdges, origin: [f32; 3], dir: [f32; 3]) -> Option<(f32, f32, f32)> {
    let p = cross3(dir, e.e2);
    let det = dot3(e.e1, p);
    if det.abs() < 1e-12 {
        return None;
    }
    let inv = 1.0 / det;
    let s = sub3(origin, e.v0);
    let b1 = dot3(s, p) * inv;
    if !(-BARY_SLACK..=1.0 + BARY_SLACK).contains(&b1) {
        return None;
    }
    let q = cross3(s, e.e1);
    let b2 = dot3(dir, q) * inv;
    if b2 < -BARY_SLACK || b1 + b2 > 1.0 + BARY_SLACK {
        return None;
    }
    Some((dot3(e.e2, q) * inv, b1, b2))
}

/// Entry parameter of the ray into the node's box, or infinity when it misses or enters beyond `t_max`.
#[inline]
fn box_entry(node: &BvhNode, origin: [f32; 3], inv: [f32; 3], t_max: f32) -> f32 {
    let mut t0 = 0.0f32;
    let mut t1 = t_max;
    for k in 0..3 {
        let a = (node.min[k] - origin[k]) * inv[k];
        let b = (node.max[k] - origin[k]) * inv[k];
        // NaN (0 · ∞ on a box face) must not shrink the interval: min/max ignore a NaN operand.
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    if t0 <= t1 { t0 } else { f32::INFINITY }
}

fn bounds_of(triangles: &[MeshTriangle], order: &[u32]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in order {
        for p in &triangles[i as usize].positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    (lo, hi)
}

fn half_area(lo: [f32; 3], hi: [f32; 3]) -> f32 {
    let d = [0, 1, 2].map(|k| (hi[k] - lo[k]).max(0.0));
    d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
}

/// Builds the subtree over `order` (triangles `offset..offset + order.len()` of the final order).
fn build_node(
    triangles: &[MeshTriangle],
    centroids: &[[f32; 3]],
    order: &mut [u32],
    offset: usize,
    depth: usize,
    nodes: &mut Vec<BvhNode>,
) {
    let (lo, hi) = bounds_of(triangles, order);
    let me = nodes.len();
    nodes.push(BvhNode {
        min: lo.map(|v| v - BOX_PAD),
        max: hi.map(|v| v + BOX_PAD),
        start: offset as u32,
        count: order.len() as u32,
    });
    // The traversal stack holds 64 entries: stay well inside it.
    if order.len() <= LEAF_SIZE || depth >= MAX_DEPTH {
        return;
    }
    // Binned SAH over centroids on each axis.
    let mut c_lo = [f32::INFINITY; 3];
    let mut c_hi = [f32::NEG_INFINITY; 3];
    for &i in order.iter() {
        let c = centroids[i as usize];
        for k in 0..3 {
            c_lo[k] = c_lo[k].min(c[k]);
            c_hi[k] = c_hi[k].max(c[k]);
        }
    }
    let mut best: Option<(f32, usize, f32)> = None; // (cost, axis, split position)
    for axis in 0..3 {
        let extent = c_hi[axis] - c_lo[axis];
        if extent <= 1e-9 {
            continue;
        }
        let mut counts = [0usize; BINS];
        let mut b_lo = [[f32::INFINITY; 3]; BINS];
        let mut b_hi = [[f32::NEG_INFINITY; 3]; BINS];
        let bin_of = |c: f32| (((c - c_lo[axis]) / extent * BINS as f32) as usize).min(BINS - 1);
        for &i in order.iter() {
            let b = bin_of(centroids[i as usize][axis]);
            counts[b] += 1;
            for p in &triangles[i as usize].positions {
                for k in 0..3 {
                    b_lo[b][k] = b_lo[b][k].min(p[k]);
                    b_hi[b][k] = b_hi[b][k].max(p[k]);
                }
            }
        }
        // Sweep from the right to get the right-side areas, then from the left.
        let mut right_cost = [0.0f32; BINS];
        let (mut lo_acc, mut hi_acc, mut n) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3], 0usize);
        for b in (1..BINS).rev() {
            for k in 0..3 {
                lo_acc[k] = lo_acc[k].min(b_lo[b][k]);
                hi_acc[k] = hi_acc[k].max(b_hi[b][k]);
            }
            n += counts[b];
            right_cost[b] = if n > 0 {
                n as f32 * half_area(lo_acc, hi_acc)
            } else {
                0.0
            };
        }
        let (mut lo_acc, mut hi_acc, mut n) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3], 0usize);
        for b in 0..BINS - 1 {
            for k in 0..3 {
                lo_acc[k] = lo_acc[k].min(b_lo[b][k]);
                hi_acc[k] = hi_acc[k].max(b_hi[b][k]);
            }
            n += counts[b];
            if n == 0 || n == order.len() {
                continue;
            }
            let cost = n as f32 * half_area(lo_acc, hi_acc) + right_cost[b + 1];
            if best.is_none_or(|(c, _, _)| cost < c) {
                let split = c_lo[axis] + extent * (b + 1) as f32 / BINS as f32;
                best = Some((cost, axis, split));
            }
        }
    }
    let leaf_cost = order.len() as f32 * half_area(lo, hi);
    let mid = match best {
        Some((cost, axis, split)) if cost < leaf_cost || order.len() > 4 * LEAF_SIZE => {
            let mut mid = partition(order, |i| centroids[i as usize][axis] < split);
            if mid == 0 || mid == order.len() {
                mid = order.len() / 2;
            }
            mid
        }
        Some(_) => return,
        None if order.len() > 4 * LEAF_SIZE => order.len() / 2, // all centroids coincide
        None => return,
    };
    let (left, right) = order.split_at_mut(mid);
    build_node(triangles, centroids, left, offset, depth + 1, nodes);
    let right_index = nodes.len() as u32;
    build_node(triangles, centroids, right, offset + mid, depth + 1, nodes);
    nodes[me].count = 0;
    nodes[me].start = right_index;
}

/// In-place partition; returns how many elements satisfy `pred` (now at the front).
fn partition(order: &mut [u32], pred: impl Fn(u32) -> bool) -> usize {
    let mut mid = 0;
    for i in 0..order.len() {
        if pred(order[i]) {
            order.swap(i, mid);
            mid += 1;
        }
    }
    mid
}

/// A category from an object's name (case-insensitive substring match, walls and floors first).
pub fn category_from_name(name: &str) -> Category {
    let name = name.to_lowercase();
    const KEYS: [(&str, Category); 25] = [
        ("wall", Category::Wall),
        ("floor", Category::Floor),
        ("terrain", Category::Floor),
        ("ground", Category::Floor),
        ("stair", Category::Floor),
        ("ceiling", Category::Ceiling),
        ("cabinet", Category::Cabinet),
        ("wardrobe", Category::Cabinet),
        ("drawer", Category::Cabinet),
        ("bed", Category::Bed),
        ("sofa", Category::Sofa),
        ("couch", Category::Sofa),
        ("table", Category::Table),
        ("desk", Category::Table),
        ("chair", Category::Chair),
        ("stool", Category::Chair),
        ("shelf", Category::Shelf),
        ("bookcase", Category::Shelf),
        ("plant", Category::Plant),
        ("television", Category::Television),
        ("tv", Category::Television),
        ("counter", Category::Counter),
        ("trash", Category::Bin),
        ("bin", Category::Bin),
        ("other", Category::Other),
    ];
    KEYS.iter()
        .find(|(key, _)| name.contains(key))
        .map_or(Category::Other, |(_, c)| *c)
}

/// Triangles as read from a file (file frame), with their instances' names and the textures.
#[derive(Debug, Default)]
struct RawMesh {
    triangles: Vec<MeshTriangle>,
    /// Name of instance `FIRST_MESH_INSTANCE + i`.
    names: Vec<String>,
    textures: Vec<MeshTexture>,
    /// Per triangle, an index into `material_names` (`u32::MAX`: no material).
    materials: Vec<u32>,
    material_names: Vec<String>,
}

impl RawMesh {
    /// The index of a material by name (added when new).
    fn material(&mut self, name: Option<&str>) -> u32 {
        let Some(name) = name else { return u32::MAX };
        match self.material_names.iter().position(|n| n == name) {
            Some(i) => i as u32,
            None => {
                self.material_names.push(name.to_string());
                (self.material_names.len() - 1) as u32
            }
        }
    }
}

fn format_error(path: &Path, reason: impl Into<String>) -> SimError {
    SimError::MeshFormat {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Loads a mesh file as a [`Scene`]; the parser is picked by extension (`.obj`, `.gltf`, `.glb`).
pub fn load_mesh_scene(path: &Path, options: &MeshOptions) -> Result<Scene, SimError> {
    if !(options.scale.is_finite() && options.scale > 0.0) {
        return Err(format_error(
            path,
            format!("scale must be a positive number, not {}", options.scale),
        ));
    }
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let bytes = std::fs::read(path).map_err(|source| SimError::MeshRead {
        path: path.to_path_buf(),
        source,
    })?;
    let raw = match extension.as_str() {
        "obj" => read_obj(path, &bytes)?,
        "gltf" => read_gltf(path, &bytes)?,
        "glb" => {
            if bytes.get(..4) != Some(b"glTF".as_slice()) {
                let found = bytes.get(..4).unwrap_or(&bytes);
                return Err(format_error(
                    path,
                    format!("not a GLB file: magic bytes {found:?}, expected \"glTF\""),
                ));
            }
            read_gltf(path, &bytes)?
        }
        _ => {
            return Err(SimError::MeshExtension {
                path: path.to_path_buf(),
            });
        }
    };
    assemble(path, raw, options)
}

// ---------------------------------------------------------------------------------------------- OBJ

fn read_obj(path: &Path, bytes: &[u8]) -> Result<RawMesh, SimError> {
    let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let mtl_failures: RefCell<Vec<SimError>> = RefCell::new(Vec::new());
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    let loaded = tobj::load_obj_buf(&mut BufReader::new(bytes), &options, |mtl: &Path| {
        let file = dir.join(mtl);
        match std::fs::read(&file) {
            Ok(data) => tobj::load_mtl_buf(&mut BufReader::new(data.as_slice())).inspect_err(|e| {
                mtl_failures.borrow_mut().push(SimError::MeshFile {
                    path: path.to_path_buf(),
                    file: file.clone(),
                    reason: format!("material library: {e}"),
                });
            }),
            Err(e) => {
                mtl_failures.borrow_mut().push(SimError::MeshFile {
                    path: path.to_path_buf(),
                    file,
                    reason: format!("material library cannot be read: {e}"),
                });
                Err(tobj::LoadError::OpenFileFailed)
            }
        }
    });
    if let Some(first) = mtl_failures.into_inner().into_iter().next() {
        return Err(first);
    }
    let (models, materials) = loaded.map_err(|e| format_error(path, format!("OBJ: {e}")))?;
    let materials = materials.map_err(|e| format_error(path, format!("OBJ materials: {e}")))?;

    let mut raw = RawMesh::default();
    // Textures by resolved file, and material index → texture index.
    let mut texture_of_file: HashMap<PathBuf, u32> = HashMap::new();
    let mut material_texture: Vec<Option<u32>> = Vec::with_capacity(materials.len());
    for m in &materials {
        let Some(name) = m
            .diffuse_texture
            .as_deref()
            .map(texture_file_name)
            .filter(|n| !n.is_empty())
        else {
            material_texture.push(None);
            continue;
        };
        let file = dir.join(name);
        let index = match texture_of_file.get(&file) {
            Some(&i) => i,
            None => {
                let texture = read_texture_file(path, &file)?;
                let i = raw.textures.len() as u32;
                raw.textures.push(texture);
                texture_of_file.insert(file, i);
                i
            }
        };
        material_texture.push(Some(index));
    }

    let mut instance_of_name: HashMap<String, u32> = HashMap::new();
    for model in &models {
        let mesh = &model.mesh;
        let instance = match instance_of_name.get(&model.name) {
            Some(&id) => id,
            None => {
                let id = FIRST_MESH_INSTANCE + raw.names.len() as u32;
                raw.names.push(model.name.clone());
                instance_of_name.insert(model.name.clone(), id);
                id
            }
        };
        let material = mesh.material_id.and_then(|i| materials.get(i));
        let material_index = raw.material(material.map(|m| m.name.as_str()));
        let texture = mesh
            .material_id
            .and_then(|i| material_texture.get(i).copied().flatten());
        let has_colours = !mesh.vertex_color.is_empty();
        let base = match material.and_then(|m| m.diffuse) {
            Some(kd) => kd,
            None if texture.is_some() || has_colours => [1.0; 3],
            None => [0.8; 3],
        };
        let vertices = mesh.positions.len() / 3;
        if mesh.indices.len() % 3 != 0 {
            return Err(format_error(
                path,
                format!("object {:?}: faces are not triangles", model.name),
            ));
        }
        for (f, face) in mesh.indices.chunks_exact(3).enumerate() {
            let mut tri = MeshTriangle {
                positions: [[0.0; 3]; 3],
                colours: [base; 3],
                uvs: [[0.0; 2]; 3],
                texture,
                instance,
            };
            for (c, &index) in face.iter().enumerate() {
                let i = index as usize;
                if i >= vertices {
                    return Err(format_error(
                        path,
                        format!(
                            "object {:?}, face {f}: vertex index {} out of range ({vertices} vertices)",
                            model.name,
                            i + 1
                        ),
                    ));
                }
                tri.positions[c] = [
                    mesh.positions[3 * i],
                    mesh.positions[3 * i + 1],
                    mesh.positions[3 * i + 2],
                ];
                if has_colours && let Some(rgb) = mesh.vertex_color.get(3 * i..3 * i + 3) {
                    for k in 0..3 {
                        tri.colours[c][k] = base[k] * rgb[k];
                    }
                }
                if let Some(uv) = mesh.texcoords.get(2 * i..2 * i + 2) {
                    // OBJ's v grows upwards in the image; ours grows downwards (as glTF's).
                    tri.uvs[c] = [uv[0], 1.0 - uv[1]];
                }
            }
            raw.triangles.push(tri);
            raw.materials.push(material_index);
        }
    }
    Ok(raw)
}

/// The file name of a `map_Kd` statement, without its options (`-s 1 1 1 wood.png` → `wood.png`).
fn texture_file_name(map: &str) -> &str {
    let map = map.trim();
    if map.starts_with('-') {
        map.split_whitespace().last().unwrap_or("")
    } else {
        map
    }
}

fn read_texture_file(path: &Path, file: &Path) -> Result<MeshTexture, SimError> {
    let bytes = std::fs::read(file).map_err(|e| SimError::MeshFile {
        path: path.to_path_buf(),
        file: file.to_path_buf(),
        reason: format!("texture cannot be read: {e}"),
    })?;
    decode_texture(&bytes).map_err(|reason| SimError::MeshFile {
        path: path.to_path_buf(),
        file: file.to_path_buf(),
        reason,
    })
}

fn decode_texture(bytes: &[u8]) -> Result<MeshTexture, String> {
    let image = image::load_from_memory(bytes).map_err(|e| format!("texture cannot be decoded: {e}"))?;
    let rgb = image.to_rgb8();
    Ok(MeshTexture {
        width: rgb.width(),
        height: rgb.height(),
        rgb: rgb.into_raw(),
    })
}

// --------------------------------------------------------------------------------------------- glTF

/// 4×4 column-major matrix product `a · b`.
fn mat_mul(a: &[[f32; 4]; 4], b: &[[f32; 4]; 4]) -> [[f32; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for col in 0..4 {
        for row in 0..4 {
            out[col][row] = (0..4).map(|k| a[k][row] * b[col][k]).sum();
        }
    }
    out
}

fn transform_point(m: &[[f32; 4]; 4], p: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|r| m[0][r] * p[0] + m[1][r] * p[1] + m[2][r] * p[2] + m[3][r])
}

/// Linear to display (sRGB-like, gamma 2.2) colour: glTF factors and vertex colours are linear.
fn to_display(c: f32) -> f32 {
    c.clamp(0.0, 1.0).powf(1.0 / 2.2)
}

fn is_data_uri(uri: &str) -> bool {
    uri.starts_with("data:")
}

/// Decodes the payload of a base64 `data:` URI.
fn decode_data_uri(uri: &str) -> Option<Vec<u8>> {
    let (header, payload) = uri.split_once(',')?;
    if !header.ends_with(";base64") {
        return None;
    }
    let value = |c: u8| match c {
        b'A'..=b'Z' => Some(u32::from(c - b'A')),
        b'a'..=b'z' => Some(u32::from(c - b'a') + 26),
        b'0'..=b'9' => Some(u32::from(c - b'0') + 52),
        b'+' | b'-' => Some(62),
        b'/' | b'_' => Some(63),
        _ => None,
    };
    let mut out = Vec::with_capacity(payload.len() * 3 / 4);
    let (mut acc, mut bits) = (0u32, 0u32);
    for c in payload.bytes().filter(|c| !c.is_ascii_whitespace() && *c != b'=') {
        acc = (acc << 6) | value(c)?;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    Some(out)
}

fn read_gltf(path: &Path, bytes: &[u8]) -> Result<RawMesh, SimError> {
    let base = path.parent().unwrap_or(Path::new("."));
    let gltf = gltf::Gltf::from_slice(bytes).map_err(|e| format_error(path, format!("glTF: {e}")))?;
    let document = gltf.document;
    for buffer in document.buffers() {
        if let gltf::buffer::Source::Uri(uri) = buffer.source()
            && !is_data_uri(uri)
            && !base.join(uri).is_file()
        {
            return Err(SimError::MeshFile {
                path: path.to_path_buf(),
                file: base.join(uri),
                reason: "buffer file is missing".into(),
            });
        }
    }
    let buffers = gltf::import_buffers(&document, Some(base), gltf.blob)
        .map_err(|e| format_error(path, format!("glTF buffers: {e}")))?;

    let mut raw = RawMesh::default();
    for image in document.images() {
        let texture = match image.source() {
            gltf::image::Source::View { view, .. } => {
                let data = buffers
                    .get(view.buffer().index())
                    .and_then(|b| b.0.get(view.offset()..view.offset() + view.length()))
                    .ok_or_else(|| {
                        format_error(path, format!("image {}: buffer view out of range", image.index()))
                    })?;
                decode_texture(data)
                    .map_err(|e| format_error(path, format!("image {}: {e}", image.index())))?
            }
            gltf::image::Source::Uri { uri, .. } if is_data_uri(uri) => {
                let data = decode_data_uri(uri)
                    .ok_or_else(|| format_error(path, format!("image {}: bad data URI", image.index())))?;
                decode_texture(&data)
                    .map_err(|e| format_error(path, format!("image {}: {e}", image.index())))?
            }
            gltf::image::Source::Uri { uri, .. } => read_texture_file(path, &base.join(uri))?,
        };
        raw.textures.push(texture);
    }

    let roots: Vec<gltf::Node<'_>> = match document.default_scene().or_else(|| document.scenes().next()) {
        Some(scene) => scene.nodes().collect(),
        None => document.nodes().collect(),
    };
    let identity = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let mut stack: Vec<(gltf::Node<'_>, [[f32; 4]; 4], usize)> =
        roots.into_iter().rev().map(|n| (n, identity, 0)).collect();
    while let Some((node, parent, depth)) = stack.pop() {
        if depth > 64 {
            return Err(format_error(path, "glTF node hierarchy is deeper than 64 levels"));
        }
        let world = mat_mul(&parent, &node.transform().matrix());
        if let Some(mesh) = node.mesh() {
            let name = node
                .name()
                .or(mesh.name())
                .map_or_else(|| format!("node {}", node.index()), str::to_string);
            let instance = FIRST_MESH_INSTANCE + raw.names.len() as u32;
            raw.names.push(name.clone());
            for primitive in mesh.primitives() {
                read_primitive(path, &name, &primitive, &buffers, &world, instance, &mut raw)?;
            }
        }
        for child in node.children().collect::<Vec<_>>().into_iter().rev() {
            stack.push((child, world, depth + 1));
        }
    }
    Ok(raw)
}

fn read_primitive(
    path: &Path,
    name: &str,
    primitive: &gltf::Primitive<'_>,
    buffers: &[gltf::buffer::Data],
    world: &[[f32; 4]; 4],
    instance: u32,
    raw: &mut RawMesh,
) -> Result<(), SimError> {
    if primitive.mode() != gltf::mesh::Mode::Triangles {
        return Ok(()); // points, lines and strips carry no surfaces we draw
    }
    let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
    let positions: Vec<[f32; 3]> = reader
        .read_positions()
        .ok_or_else(|| {
            format_error(
                path,
                format!("mesh {name:?}: a primitive has no readable POSITION"),
            )
        })?
        .map(|p| transform_point(world, p))
        .collect();
    let material = primitive.material();
    let material_name = match (material.name(), material.index()) {
        (Some(name), _) => Some(name.to_string()),
        (None, Some(i)) => Some(format!("material {i}")),
        (None, None) => None,
    };
    let material_index = raw.material(material_name.as_deref());
    let pbr = material.pbr_metallic_roughness();
    let factor = pbr.base_color_factor();
    let texture = pbr.base_color_texture();
    let colours: Option<Vec<[f32; 3]>> = reader.read_colors(0).map(|c| c.into_rgb_f32().collect());
    let uvs: Option<Vec<[f32; 2]>> = texture
        .as_ref()
        .and_then(|t| reader.read_tex_coords(t.tex_coord()))
        .map(|t| t.into_f32().collect());
    let texture_index = texture.as_ref().map(|t| t.texture().source().index() as u32);
    if let Some(i) = texture_index
        && i as usize >= raw.textures.len()
    {
        return Err(format_error(
            path,
            format!("mesh {name:?}: texture image {i} is missing"),
        ));
    }
    let indices: Vec<u32> = match reader.read_indices() {
        Some(i) => i.into_u32().collect(),
        None => (0..positions.len() as u32).collect(),
    };
    for (what, len) in [
        ("COLOR_0", colours.as_ref().map(Vec::len)),
        ("TEXCOORD", uvs.as_ref().map(Vec::len)),
    ] {
        if let Some(len) = len
            && len < positions.len()
        {
            return Err(format_error(
                path,
                format!(
                    "mesh {name:?}: {what} has {len} entries for {} vertices",
                    positions.len()
                ),
            ));
        }
    }
    for (f, face) in indices.chunks_exact(3).enumerate() {
        let mut tri = MeshTriangle {
            positions: [[0.0; 3]; 3],
            colours: [[1.0; 3]; 3],
            uvs: [[0.0; 2]; 3],
            texture: texture_index,
            instance,
        };
        for (c, &index) in face.iter().enumerate() {
            let i = index as usize;
            let Some(&p) = positions.get(i) else {
                return Err(format_error(
                    path,
                    format!(
                        "mesh {name:?}, triangle {f}: index {i} out of range ({} vertices)",
                        positions.len()
                    ),
                ));
            };
            tri.positions[c] = p;
            let vertex = colours
                .as_ref()
                .and_then(|v| v.get(i))
                .copied()
                .unwrap_or([1.0; 3]);
            tri.colours[c] = [0, 1, 2].map(|k| to_display(factor[k] * vertex[k]));
            if let Some(uv) = uvs.as_ref().and_then(|v| v.get(i)) {
                tri.uvs[c] = *uv;
            }
        }
        raw.triangles.push(tri);
        raw.materials.push(material_index);
    }
    Ok(())
}

// ----------------------------------------------------------------------------------- the scene

/// File frame → world frame (scale, then the up-axis rotation).
fn to_world(p: [f32; 3], options: &MeshOptions) -> [f32; 3] {
    let [x, y, z] = p.map(|c| c * options.scale);
    match options.up {
        UpAxis::Y => [x, y, z],
        UpAxis::Z => [x, z, -y],
    }
}

/// Share of the surface area facing each world axis (within 30°), for the lying-on-its-side check.
fn facing_shares(triangles: &[MeshTriangle]) -> [f32; 3] {
    let mut share = [0.0f32; 3];
    let mut total = 0.0f32;
    let cos = 30f32.to_radians().cos();
    for t in triangles {
        let n = triangle_normal(&t.positions);
        let area = dot3(n, n).sqrt();
        total += area;
        if area > 0.0 {
            for k in 0..3 {
                if n[k].abs() >= cos * area {
                    share[k] += area;
                }
            }
        }
    }
    share.map(|s| s / total.max(f32::MIN_POSITIVE))
}

/// Which file axis a world axis is, for messages.
fn file_axis(world: usize, up: UpAxis) -> &'static str {
    match (up, world) {
        (_, 0) => "x",
        (UpAxis::Y, 1) | (UpAxis::Z, 2) => "y",
        _ => "z",
    }
}

fn assemble(path: &Path, mut raw: RawMesh, options: &MeshOptions) -> Result<Scene, SimError> {
    if raw.triangles.is_empty() {
        return Err(SimError::MeshEmpty {
            path: path.to_path_buf(),
        });
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for tri in &mut raw.triangles {
        for p in &mut tri.positions {
            *p = to_world(*p, options);
            if !p.iter().all(|c| c.is_finite()) {
                return Err(format_error(path, "a vertex position is not a finite number"));
            }
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    // The floor plan's min corner becomes (0, 0); heights wait for the level.
    for tri in &mut raw.triangles {
        for p in &mut tri.positions {
            p[0] -= lo[0];
            p[2] -= lo[2];
        }
    }
    let extent = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    let up_name = match options.up {
        UpAxis::Y => "y",
        UpAxis::Z => "z",
    };
    // Lying on its side: far more area faces along a horizontal axis than up or down.
    let shares = facing_shares(&raw.triangles);
    let side = if shares[0] >= shares[2] { 0 } else { 2 };
    let lying = (shares[side] > 2.0 * shares[1]).then(|| {
        format!(
            "with up={up_name}, {:.0} % of the surface area faces up or down and {:.0} % faces along the file's {} axis: \
             the mesh looks as if lying on its side (try ?up={})",
            100.0 * shares[1],
            100.0 * shares[side],
            file_axis(side, options.up),
            file_axis(side, options.up),
        )
    });
    let positions: Vec<[[f32; 3]; 3]> = raw.triangles.iter().map(|t| t.positions).collect();
    // Ungrouped meshes: instances from components and materials, their categories from the split
    // (grouped ones read theirs from the names).
    let mut categories: Option<Vec<Category>> = None;
    if raw.names.len() <= 1 {
        let (piece, pieces) = crate::split::split_instances(&positions, &raw.materials, &raw.material_names);
        for (tri, p) in raw.triangles.iter_mut().zip(piece) {
            tri.instance = FIRST_MESH_INSTANCE + p;
        }
        categories = Some(pieces.iter().map(|p| p.category).collect());
        raw.names = pieces.into_iter().map(|p| p.name).collect();
    }
    let plan = Rect::new(0.0, 0.0, extent[0], extent[2]);
    let config = WalkConfig::default();
    let field = HeightField::build(&positions, plan, &config).map_err(|e| {
        format_error(
            path,
            format!(
                "{e} (at scale {} a file unit is {} m; ?scale=0.01 reads centimetres, 0.001 millimetres)",
                options.scale, options.scale
            ),
        )
    })?;
    drop(positions);
    let mut levels = field.levels();
    if levels.is_empty() {
        levels = field.open_levels();
        if !levels.is_empty() {
            tracing::warn!(
                "{}: no floor has a ceiling over it; levels are chosen by their open area",
                path.display()
            );
        }
    }
    let describe = |levels: &[crate::walkable::Level]| {
        levels
            .iter()
            .enumerate()
            .map(|(i, l)| format!("{i}: {:.1} m² at {:.2} m", l.area, l.height))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if levels.is_empty() {
        let largest = field
            .regions
            .iter()
            .max_by_key(|r| r.covered_cells)
            .map(|r| {
                format!(
                    "{:.2} m² under a ceiling at {:.2} m",
                    field.area(r.covered_cells),
                    r.height
                )
            })
            .unwrap_or_else(|| "none".into());
        let mut reason = format!(
            "no walkable floor of a room's size (at least {} m²): the largest \
             is {largest}; the mesh spans {:.1} × {:.1} × {:.1} m (x, up, z) at scale {}",
            crate::walkable::MIN_LEVEL_AREA,
            extent[0],
            extent[1],
            extent[2],
            options.scale
        );
        if let Some(lying) = &lying {
            reason.push_str("; ");
            reason.push_str(lying);
        }
        return Err(format_error(path, reason));
    }
    let level = match options.level {
        Some(n) => *levels.get(n).ok_or_else(|| {
            format_error(
                path,
                format!(
                    "level {n}: the mesh has {} level(s) ({})",
                    levels.len(),
                    describe(&levels)
                ),
            )
        })?,
        None => *levels
            .iter()
            .max_by(|a, b| a.area.total_cmp(&b.area))
            .unwrap_or(&levels[0]),
    };
    if let Some(lying) = &lying {
        // A side view still finds floors (wall faces turned flat), but small ones at many heights
        // that cover little of the plan; a real building lying this way is refused, a narrow one
        // standing upright (a corridor scanned without its ceiling) only warned about.
        let covered = level.area / (extent[0] * extent[2]).max(f32::MIN_POSITIVE);
        if covered < LYING_COVERAGE {
            return Err(format_error(
                path,
                format!(
                    "{lying}; its largest floor, {:.1} m², covers {:.0} % of the {:.1} × {:.1} m plan ({} levels)",
                    level.area,
                    100.0 * covered,
                    extent[0],
                    extent[2],
                    levels.len()
                ),
            ));
        }
        tracing::warn!("{}: {lying}", path.display());
    }
    if level.area > MAX_PLAUSIBLE_FLOOR {
        tracing::warn!(
            "{}: the chosen level's floor is {:.0} m², more than a building's ({MAX_PLAUSIBLE_FLOOR} m²): is the scale ({}) right?",
            path.display(),
            level.area,
            options.scale
        );
    }
    tracing::info!(
        "{}: levels {}; using {:.1} m² at {:.2} m",
        path.display(),
        describe(&levels),
        level.area,
        level.height
    );
    // The level's floor becomes y = 0, where the camera's mount height is measured from.
    for tri in &mut raw.triangles {
        for p in &mut tri.positions {
            p[1] -= level.height;
        }
    }
    let mut instances: Vec<MeshInstance> = raw
        .names
        .iter()
        .enumerate()
        .map(|(i, name)| MeshInstance {
            id: FIRST_MESH_INSTANCE + i as u32,
            name: name.clone(),
            category: categories
                .as_ref()
                .and_then(|c| c.get(i).copied())
                .unwrap_or_else(|| category_from_name(name)),
            min: [f32::INFINITY; 3],
            max: [f32::NEG_INFINITY; 3],
        })
        .collect();
    for tri in &raw.triangles {
        if let Some(inst) = instances.get_mut((tri.instance - FIRST_MESH_INSTANCE) as usize) {
            for p in &tri.positions {
                for k in 0..3 {
                    inst.min[k] = inst.min[k].min(p[k]);
                    inst.max[k] = inst.max[k].max(p[k]);
                }
            }
        }
    }
    instances.retain(|i| i.min[0] <= i.max[0]);
    let bounds = field.region_rect(level.region);
    let collision = field
        .blocked_rectangles(level.region)
        .into_iter()
        .map(|footprint| SceneBox {
            footprint,
            y0: 0.0,
            y1: PROXY_HIGH,
            instance: 0,
            category: Category::Other,
            texture: 0,
        })
        .collect();
    let height = hi[1] - level.height;
    // Rooms from the geometry (the parts doorways cut apart), so teach routes tour rooms; a
    // single open space stays one room of the whole scene.
    let mut rooms: Vec<Room> = field
        .rooms(level.region, crate::walkable::ROOM_CORE)
        .into_iter()
        .enumerate()
        .map(|(i, rect)| Room {
            rect,
            name: format!("room {i}"),
        })
        .collect();
    if rooms.len() < 2 {
        rooms = vec![Room {
            rect: bounds,
            name: "scene".into(),
        }];
    }
    let floor = field.floor_map(level.region, level.height);
    let mut geometry = MeshGeometry::new(raw.triangles, raw.textures, instances);
    geometry.file_origin = [lo[0], level.height, lo[2]];
    // A flat level keeps the camera at its mount height everywhere, as a procedural house does.
    geometry.floor = (floor.relief() > FLAT_FLOOR).then_some(floor);
    Ok(Scene {
        name: format!("mesh:{}", path.display()),
        bounds,
        height,
        boxes: Vec::new(),
        rooms,
        doors: Vec::new(),
        floor_texture: 0,
        ceiling_texture: 0,
        textures: crate::texture::TextureStyle::default(),
        mesh: Some(Arc::new(geometry)),
        collision,
    })
}

/// A level whose floor stays within this of its height (metres) is flat.
pub const FLAT_FLOOR: f32 = 1e-3;

/// A mesh that looks as if lying on its side is refused when its largest floor covers less than
/// this share of the plan.
pub const LYING_COVERAGE: f32 = 0.5;

/// Largest floor (square metres) of a level before the loader asks whether the scale is right.
pub const MAX_PLAUSIBLE_FLOOR: f32 = 50_000.0;

#[cfg(test)]
mod tests {
    use super::*;

    fn tri(a: [f32; 3], b: [f32; 3], c: [f32; 3], instance: u32) -> MeshTriangle {
        MeshTriangle {
            positions: [a, b, c],
            colours: [[1.0; 3]; 3],
            uvs: [[0.0; 2]; 3],
            texture: None,
            instance,
        }
    }

    #[test]
    fn bvh_agrees_with_brute_force() {
        // Deterministic pseudo-random triangles in a 10 m cube.
        let mut state = 0x2545_f491_u32;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 8) as f32 / (1u32 << 24) as f32
        };
        let triangles: Vec<MeshTriangle> = (0..3000)
            .map(|i| {
                let c = [next() * 10.0, next() * 10.0, next() * 10.0];
                let p = |c: [f32; 3], r: &mut dyn FnMut() -> f32| [0, 1, 2].map(|k| c[k] + r() - 0.5);
                tri(p(c, &mut next), p(c, &mut next), p(c, &mut next), i)
            })
            .collect();
        let mesh = MeshGeometry::new(triangles, Vec::new(), Vec::new());
        let mut hits = 0;
        for _ in 0..2000 {
            let o = [next() * 10.0, next() * 10.0, next() * 10.0];
            let d = [next() - 0.5, next() - 0.5, next() - 0.5];
            let fast = mesh.intersect(o, d, 1e-4, f32::INFINITY);
            let brute = mesh
                .edges
                .iter()
                .enumerate()
                .filter_map(|(i, e)| moller_trumbore(e, o, d).map(|(t, _, _)| (t, i)))
                .filter(|(t, _)| *t > 1e-4)
                .min_by(|a, b| a.0.total_cmp(&b.0));
            match (fast, brute) {
                (Some(f), Some((t, _))) => {
                    assert!((f.t - t).abs() < 1e-5, "{} vs {t}", f.t);
                    hits += 1;
                }
                (None, None) => {}
                (f, b) => panic!("{f:?} vs {b:?}"),
            }
        }
        assert!(hits > 500, "{hits}");
    }

    #[test]
    fn names_give_categories() {
        assert_eq!(category_from_name("Kitchen_Cabinet.003"), Category::Cabinet);
        assert_eq!(category_from_name("OfficeChair"), Category::Chair);
        assert_eq!(category_from_name("bedroom wall"), Category::Wall);
        assert_eq!(category_from_name("Floor_tiles"), Category::Floor);
        assert_eq!(category_from_name("lamp"), Category::Other);
    }

    #[test]
    fn textures_wrap_and_data_uris_decode() {
        let texture = MeshTexture {
            width: 2,
            height: 1,
            rgb: vec![255, 0, 0, 0, 0, 255],
        };
        // Texel centres, and the same point one period over.
        assert_eq!(texture.sample([0.25, 0.5]), [1.0, 0.0, 0.0]);
        assert_eq!(texture.sample([1.75, -0.5]), [0.0, 0.0, 1.0]);
        // Between the right texel and the wrapped-around left one.
        let mid = texture.sample([1.0, 0.5]);
        assert!((mid[0] - 0.5).abs() < 1e-6 && (mid[2] - 0.5).abs() < 1e-6);
        assert_eq!(
            decode_data_uri("data:application/octet-stream;base64,TWFuIGlzIGRpc3Rpbmd1aXNoZWQ=").unwrap(),
            b"Man is distinguished"
        );
        assert!(decode_data_uri("data:text/plain,hello").is_none());
    }

    #[test]
    fn z_up_turns_properly() {
        let z = MeshOptions {
            up: UpAxis::Z,
            scale: 2.0,
            level: None,
        };
        // File up (z) becomes world up (y); file x stays x; handedness is kept (det +1).
        assert_eq!(to_world([0.0, 0.0, 1.0], &z), [0.0, 2.0, 0.0]);
        assert_eq!(to_world([1.0, 0.0, 0.0], &z), [2.0, 0.0, 0.0]);
        let (x, y, zz) = (
            to_world([1.0, 0.0, 0.0], &z),
            to_world([0.0, 1.0, 0.0], &z),
            to_world([0.0, 0.0, 1.0], &z),
        );
        assert!((dot3(cross3(x, y), zz) - 8.0).abs() < 1e-6);
    }
}
