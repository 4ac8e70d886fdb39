//! Procedural houses as mesh files (OBJ with MTL and a PNG atlas, or a binary glTF): the test
//! buildings the importer ([`crate::mesh`]) must handle, and our houses for other tools.
//!
//! Every box becomes a closed, textured box: its procedural texture is baked into one atlas at
//! [`ExportOptions::texels_per_metre`] (the same formulas the renderer evaluates, at the texel
//! centres). Floors and ceilings are the faces of slabs, so a storey's floor is a solid plate.
//! What the options add are the troubles real exports have:
//!
//! - `terrain`: the ground floor stands on a [`PLINTH`]-high plinth on a slab of terrain wider than
//!   the house by [`TERRAIN_MARGIN`] on every side, so the lowest point of the file is the bottom of
//!   the terrain, not the floor;
//! - `storeys`: the same house stacked `storeys` times, each floor [`SLAB`] above the ceiling
//!   below, and (from two storeys) an outside stair from the ground to the first storey's floor
//!   height along the house's south face (steps of at most [`STEP_RISE`]: the stair joins no
//!   levels for a robot that climbs a few centimetres);
//! - `groups: false`: no `o`/`g` statements (OBJ) and one node (glTF): only the materials, one per
//!   category, tell the pieces apart.
//!
//! Groups are named `{category}_{instance}_s{storey}` (walls `wall_{instance}_s{storey}`, floors
//! `floor_s{storey}`, ceilings `ceiling_s{storey}`), so [`crate::mesh::category_from_name`] reads
//! their categories back.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use gltf::json;
use json::validation::Checked::Valid;
use json::validation::USize64;

use crate::SimError;
use crate::scene::{Category, Rect, Scene};
use crate::texture::{Look, Texture};

/// Thickness of a slab between storeys and of the roof (metres).
pub const SLAB: f32 = 0.2;
/// Height of the ground floor above the terrain when there is terrain (metres).
pub const PLINTH: f32 = 0.3;
/// How far the terrain reaches past the house on every side (metres).
pub const TERRAIN_MARGIN: f32 = 4.0;
/// Thickness of the terrain slab (metres).
pub const TERRAIN_THICKNESS: f32 = 1.0;
/// Largest rise of one stair step (metres).
pub const STEP_RISE: f32 = 0.18;
/// Depth of one stair step (metres).
pub const STEP_TREAD: f32 = 0.28;
/// Width of the outside stair (metres).
pub const STAIR_WIDTH: f32 = 1.0;
/// Texels per metre of faces nobody looks at closely (slab sides, box bottoms, terrain, roof top).
const COARSE_TEXELS_PER_METRE: f32 = 8.0;
/// Width of the texture atlas (texels); it grows downwards as faces are packed.
const ATLAS_WIDTH: u32 = 4096;
/// Texels copied around each baked face so bilinear sampling never reads a neighbour.
const PAD: u32 = 2;

/// What to write.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportOptions {
    pub terrain: bool,
    /// Storeys, from 1.
    pub storeys: u32,
    /// One group (OBJ) or node (glTF) per object; `false` writes none.
    pub groups: bool,
    pub texels_per_metre: f32,
    /// Each face is cut into `subdivide × subdivide` quads (1: as drawn), for meshes as dense as
    /// scans.
    pub subdivide: u32,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            terrain: false,
            storeys: 1,
            groups: true,
            texels_per_metre: 50.0,
            subdivide: 1,
        }
    }
}

/// The file format, from the output's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFormat {
    Obj,
    Glb,
}

impl ExportFormat {
    pub fn of(path: &Path) -> Option<Self> {
        match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
            "obj" => Some(ExportFormat::Obj),
            "glb" => Some(ExportFormat::Glb),
            _ => None,
        }
    }
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    /// Every file written (the OBJ, its MTL and the atlas; or the GLB).
    pub files: Vec<std::path::PathBuf>,
    pub triangles: usize,
    pub groups: usize,
    pub atlas: [u32; 2],
    /// Height of each storey's floor in the file (metres, y up).
    pub floor_heights: Vec<f32>,
}

/// A triangle with atlas coordinates (u right, v down, in [0, 1]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tri {
    positions: [[f32; 3]; 3],
    uvs: [[f32; 2]; 3],
}

/// One object's triangles and its material (a category name).
#[derive(Debug, Clone, PartialEq)]
struct Group {
    name: String,
    material: &'static str,
    triangles: Vec<Tri>,
}

/// A rectangular face: `origin + s·u + t·v` for s, t in [0, 1].
#[derive(Debug, Clone, Copy)]
struct Face {
    origin: [f32; 3],
    u: [f32; 3],
    v: [f32; 3],
    /// Texture coordinates as the renderer's (`[along, height]` on a side, `[x, z]` on a top).
    vertical: bool,
    along_z: bool,
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn mul(a: [f32; 3], k: f32) -> [f32; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

fn length(a: [f32; 3]) -> f32 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// Shelf packing of baked faces into one atlas.
struct Atlas {
    rgb: Vec<u8>,
    height: u32,
    shelf_y: u32,
    shelf_h: u32,
    cursor_x: u32,
}

impl Atlas {
    fn new() -> Self {
        Self {
            rgb: Vec::new(),
            height: 0,
            shelf_y: 0,
            shelf_h: 0,
            cursor_x: 0,
        }
    }

    /// Room for `w × h` texels (plus padding); returns the top-left of the inner block.
    fn place(&mut self, w: u32, h: u32) -> [u32; 2] {
        let (pw, ph) = (w + 2 * PAD, h + 2 * PAD);
        if self.cursor_x + pw > ATLAS_WIDTH {
            self.shelf_y += self.shelf_h;
            self.shelf_h = 0;
            self.cursor_x = 0;
        }
        let at = [self.cursor_x + PAD, self.shelf_y + PAD];
        self.cursor_x += pw;
        self.shelf_h = self.shelf_h.max(ph);
        let needed = self.shelf_y + self.shelf_h;
        if needed > self.height {
            self.rgb.resize((needed * ATLAS_WIDTH * 3) as usize, 0);
            self.height = needed;
        }
        at
    }

    fn set(&mut self, x: u32, y: u32, c: [u8; 3]) {
        let i = ((y * ATLAS_WIDTH + x) * 3) as usize;
        self.rgb[i..i + 3].copy_from_slice(&c);
    }

    /// Bakes `face` with `texture`; returns the atlas coordinates of its four corners (origin,
    /// +u, +u+v, +v).
    fn bake(&mut self, face: &Face, texture: &Texture, texels_per_metre: f32) -> [[f32; 2]; 4] {
        let (lu, lv) = (length(face.u), length(face.v));
        let w = ((lu * texels_per_metre).ceil() as u32).clamp(1, ATLAS_WIDTH - 2 * PAD);
        let h = ((lv * texels_per_metre).ceil() as u32).max(1);
        let [x0, y0] = self.place(w, h);
        for j in 0..h + 2 * PAD {
            for i in 0..w + 2 * PAD {
                // Padding repeats the nearest edge texel.
                let ci = i.saturating_sub(PAD).min(w - 1);
                let cj = j.saturating_sub(PAD).min(h - 1);
                let s = (ci as f32 + 0.5) / w as f32;
                let t = (cj as f32 + 0.5) / h as f32;
                let p = add(add(face.origin, mul(face.u, s)), mul(face.v, t));
                let uv = if face.vertical {
                    [if face.along_z { p[2] } else { p[0] }, p[1]]
                } else {
                    [p[0], p[2]]
                };
                self.set(x0 - PAD + i, y0 - PAD + j, texture.rgb(uv, face.vertical));
            }
        }
        // Coordinates in texels for now: the atlas height is final only at the end.
        let (a, b) = (x0 as f32, y0 as f32);
        let (c, d) = ((x0 + w) as f32, (y0 + h) as f32);
        [[a, b], [c, b], [c, d], [a, d]]
    }
}

/// Builds the groups and the atlas.
struct Builder {
    groups: Vec<Group>,
    /// Faces waiting to be baked: group, face, texture, texels per metre.
    pending: Vec<(usize, Face, Texture, f32)>,
    subdivide: u32,
    atlas: Atlas,
    texels_per_metre: f32,
}

impl Builder {
    fn group(&mut self, name: String, material: &'static str) -> usize {
        if let Some(i) = self.groups.iter().position(|g| g.name == name) {
            return i;
        }
        self.groups.push(Group {
            name,
            material,
            triangles: Vec::new(),
        });
        self.groups.len() - 1
    }

    fn face(&mut self, group: usize, face: Face, texture: &Texture, detailed: bool) {
        if length(face.u) <= 0.0 || length(face.v) <= 0.0 {
            return;
        }
        let tpm = if detailed {
            self.texels_per_metre
        } else {
            COARSE_TEXELS_PER_METRE
        };
        self.pending.push((group, face, *texture, tpm));
    }

    /// Packs the faces tallest first (shelves waste little) and bakes them.
    fn bake_all(&mut self) {
        let mut pending = std::mem::take(&mut self.pending);
        let texels = |f: &Face, tpm: f32| (length(f.v) * tpm).ceil() as u32;
        pending.sort_by_key(|(_, f, _, tpm)| std::cmp::Reverse(texels(f, *tpm)));
        for (group, face, texture, tpm) in pending {
            let uv = self.atlas.bake(&face, &texture, tpm);
            let n = self.subdivide.max(1);
            let lerp2 =
                |a: [f32; 2], b: [f32; 2], t: f32| [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t];
            // Corner (s, t) of the face in [0, 1]², in space and in the atlas.
            let point = |s: f32, t: f32| add(add(face.origin, mul(face.u, s)), mul(face.v, t));
            let texel = |s: f32, t: f32| lerp2(lerp2(uv[0], uv[1], s), lerp2(uv[3], uv[2], s), t);
            let triangles = &mut self.groups[group].triangles;
            for j in 0..n {
                for i in 0..n {
                    let (s0, s1) = (i as f32 / n as f32, (i + 1) as f32 / n as f32);
                    let (t0, t1) = (j as f32 / n as f32, (j + 1) as f32 / n as f32);
                    let corners = [(s0, t0), (s1, t0), (s1, t1), (s0, t1)];
                    let p = corners.map(|(s, t)| point(s, t));
                    let q = corners.map(|(s, t)| texel(s, t));
                    triangles.push(Tri {
                        positions: [p[0], p[1], p[2]],
                        uvs: [q[0], q[1], q[2]],
                    });
                    triangles.push(Tri {
                        positions: [p[0], p[2], p[3]],
                        uvs: [q[0], q[2], q[3]],
                    });
                }
            }
        }
    }

    /// The six faces of a box, wound outwards; `top`/`bottom` override the group of those faces.
    #[allow(clippy::too_many_arguments)]
    fn solid(
        &mut self,
        footprint: Rect,
        y0: f32,
        y1: f32,
        sides: (usize, &Texture, bool),
        top: (usize, &Texture, bool),
        bottom: (usize, &Texture, bool),
    ) {
        let [x0, z0] = footprint.min;
        let [x1, z1] = footprint.max;
        let (dx, dy, dz) = (x1 - x0, y1 - y0, z1 - z0);
        let faces = [
            // -z side (looking from -z: u = +x, v = +y gives a normal toward -z).
            (
                sides,
                Face {
                    origin: [x0, y0, z0],
                    u: [0.0, dy, 0.0],
                    v: [dx, 0.0, 0.0],
                    vertical: true,
                    along_z: false,
                },
            ),
            (
                sides,
                Face {
                    origin: [x0, y0, z1],
                    u: [dx, 0.0, 0.0],
                    v: [0.0, dy, 0.0],
                    vertical: true,
                    along_z: false,
                },
            ),
            (
                sides,
                Face {
                    origin: [x0, y0, z0],
                    u: [0.0, 0.0, dz],
                    v: [0.0, dy, 0.0],
                    vertical: true,
                    along_z: true,
                },
            ),
            (
                sides,
                Face {
                    origin: [x1, y0, z0],
                    u: [0.0, dy, 0.0],
                    v: [0.0, 0.0, dz],
                    vertical: true,
                    along_z: true,
                },
            ),
            (
                top,
                Face {
                    origin: [x0, y1, z0],
                    u: [0.0, 0.0, dz],
                    v: [dx, 0.0, 0.0],
                    vertical: false,
                    along_z: false,
                },
            ),
            (
                bottom,
                Face {
                    origin: [x0, y0, z0],
                    u: [dx, 0.0, 0.0],
                    v: [0.0, 0.0, dz],
                    vertical: false,
                    along_z: false,
                },
            ),
        ];
        for ((group, texture, detailed), face) in faces {
            self.face(group, face, texture, detailed);
        }
    }
}

/// The scene's groups and atlas (atlas coordinates normalised), and each storey's floor height.
fn build(scene: &Scene, options: &ExportOptions) -> (Vec<Group>, Vec<u8>, u32, Vec<f32>) {
    let mut b = Builder {
        groups: Vec::new(),
        pending: Vec::new(),
        subdivide: options.subdivide,
        atlas: Atlas::new(),
        texels_per_metre: options.texels_per_metre,
    };
    let style = scene.textures;
    let storeys = options.storeys.max(1);
    let storey_height = scene.height + SLAB;
    let ground = if options.terrain { PLINTH } else { SLAB };
    let outer = scene.bounds;
    let slab_texture = Texture::new(scene.floor_texture ^ 0x5eed, Look::of(style, Category::Wall));
    let floor_texture = Texture::new(scene.floor_texture, Look::of(style, Category::Floor));
    let ceiling_texture = Texture::new(scene.ceiling_texture, Look::of(style, Category::Ceiling));
    let mut floor_heights = Vec::new();
    for k in 0..storeys {
        let base = k as f32 * storey_height;
        floor_heights.push(base);
        // The plate under this storey: its top is this storey's floor, its bottom the ceiling of
        // the storey below (or the ground).
        let floor = b.group(format!("floor_s{k}"), Category::Floor.name());
        let slab = b.group(format!("floor_slab_s{k}"), Category::Floor.name());
        let under = if k == 0 {
            slab
        } else {
            b.group(format!("ceiling_s{}", k - 1), Category::Ceiling.name())
        };
        let thickness = if k == 0 { ground } else { SLAB };
        b.solid(
            outer,
            base - thickness,
            base,
            (slab, &slab_texture, false),
            (floor, &floor_texture, true),
            (under, &ceiling_texture, k > 0),
        );
        for bx in &scene.boxes {
            let category = bx.category;
            let name = match category {
                Category::Wall => format!("wall_{}_s{k}", bx.instance),
                other => format!("{}_{}_s{k}", other.name(), bx.instance),
            };
            let g = b.group(name, category.name());
            let texture = Texture::new(bx.texture, Look::of(style, category));
            let on_floor = bx.y0 <= 0.0;
            b.solid(
                bx.footprint,
                base + bx.y0,
                base + bx.y1,
                (g, &texture, true),
                (g, &texture, true),
                (g, &texture, !on_floor),
            );
        }
    }
    // The roof: its bottom is the top storey's ceiling.
    let top = (storeys - 1) as f32 * storey_height + scene.height;
    let ceiling = b.group(format!("ceiling_s{}", storeys - 1), Category::Ceiling.name());
    let roof = b.group("ceiling_roof".into(), Category::Ceiling.name());
    b.solid(
        outer,
        top,
        top + SLAB,
        (roof, &slab_texture, false),
        (roof, &slab_texture, false),
        (ceiling, &ceiling_texture, true),
    );
    let terrain_top = -ground;
    if options.terrain {
        let g = b.group("terrain".into(), Category::Floor.name());
        let texture = Texture::new(scene.floor_texture ^ 0x7e44, Look::Smooth);
        b.solid(
            outer.inflated(TERRAIN_MARGIN),
            terrain_top - TERRAIN_THICKNESS,
            terrain_top,
            (g, &texture, false),
            (g, &texture, true),
            (g, &texture, false),
        );
    }
    if storeys >= 2 {
        // Outside stair along the south face, from the ground up to the first storey's floor.
        let g = b.group("stairs".into(), Category::Floor.name());
        let texture = Texture::new(scene.floor_texture ^ 0x57a1, Look::of(style, Category::Floor));
        let rise = storey_height - terrain_top;
        let steps = (rise / STEP_RISE).ceil() as usize;
        let z1 = outer.min[1] - 0.1;
        let z0 = z1 - STAIR_WIDTH;
        for i in 0..steps {
            let x0 = outer.min[0] + 0.3 + i as f32 * STEP_TREAD;
            let y1 = terrain_top + rise * (i + 1) as f32 / steps as f32;
            b.solid(
                Rect::new(x0, z0, x0 + STEP_TREAD, z1),
                terrain_top,
                y1,
                (g, &texture, true),
                (g, &texture, true),
                (g, &texture, false),
            );
        }
    }
    b.bake_all();
    let height = b.atlas.height.max(1);
    let (w, h) = (ATLAS_WIDTH as f32, height as f32);
    for g in &mut b.groups {
        for t in &mut g.triangles {
            for uv in &mut t.uvs {
                *uv = [uv[0] / w, uv[1] / h];
            }
        }
    }
    b.groups.retain(|g| !g.triangles.is_empty());
    let mut rgb = b.atlas.rgb;
    rgb.resize((ATLAS_WIDTH * height * 3) as usize, 0);
    (b.groups, rgb, height, floor_heights)
}

fn io_error(path: &Path, e: impl std::fmt::Display) -> SimError {
    SimError::MeshFile {
        path: path.to_path_buf(),
        file: path.to_path_buf(),
        reason: format!("cannot write: {e}"),
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    mnav_core::atomic_write::write_atomic(path, bytes).map_err(|e| io_error(path, e))
}

fn png(rgb: &[u8], height: u32) -> Result<Vec<u8>, String> {
    let image = image::RgbImage::from_raw(ATLAS_WIDTH, height, rgb.to_vec())
        .ok_or_else(|| "atlas size does not match its pixels".to_string())?;
    let mut bytes = Vec::new();
    image
        .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    Ok(bytes)
}

/// Writes `scene` to `path` (`.obj`: with `NAME.mtl` and `NAME.png` beside it; `.glb`: one file).
pub fn export_scene(scene: &Scene, options: &ExportOptions, path: &Path) -> Result<ExportSummary, SimError> {
    let format = ExportFormat::of(path).ok_or_else(|| SimError::MeshExtension {
        path: path.to_path_buf(),
    })?;
    if !(options.texels_per_metre.is_finite() && options.texels_per_metre > 0.0)
        || options.storeys == 0
        || options.subdivide == 0
    {
        return Err(SimError::MeshFormat {
            path: path.to_path_buf(),
            reason: format!(
                "export needs at least one storey, positive texels per metre and a subdivision of at least 1, not {}, {} and {}",
                options.storeys, options.texels_per_metre, options.subdivide
            ),
        });
    }
    let (groups, rgb, height, floor_heights) = build(scene, options);
    let atlas = png(&rgb, height).map_err(|e| io_error(path, e))?;
    let triangles = groups.iter().map(|g| g.triangles.len()).sum();
    let files = match format {
        ExportFormat::Obj => write_obj(path, &groups, &atlas, options.groups)?,
        ExportFormat::Glb => write_glb(path, &groups, atlas, options.groups)?,
    };
    Ok(ExportSummary {
        files,
        triangles,
        groups: if options.groups { groups.len() } else { 0 },
        atlas: [ATLAS_WIDTH, height],
        floor_heights,
    })
}

fn sibling(path: &Path, extension: &str) -> std::path::PathBuf {
    path.with_extension(extension)
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn write_obj(
    path: &Path,
    groups: &[Group],
    atlas: &[u8],
    named: bool,
) -> Result<Vec<std::path::PathBuf>, SimError> {
    use std::fmt::Write as _;
    let mtl_path = sibling(path, "mtl");
    let png_path = sibling(path, "png");
    let mut materials: Vec<&str> = groups.iter().map(|g| g.material).collect();
    materials.sort_unstable();
    materials.dedup();
    let mut mtl = String::from("# mast3r-nav sim export\n");
    for m in &materials {
        let _ = write!(mtl, "newmtl {m}\nKd 1 1 1\nmap_Kd {}\n\n", file_name(&png_path));
    }
    let mut obj = format!("# mast3r-nav sim export\nmtllib {}\n", file_name(&mtl_path));
    let mut vertex = 1usize;
    for g in groups {
        if named {
            let _ = writeln!(obj, "o {}", g.name);
        }
        let _ = writeln!(obj, "usemtl {}", g.material);
        for t in &g.triangles {
            for (p, uv) in t.positions.iter().zip(&t.uvs) {
                let _ = writeln!(obj, "v {} {} {}\nvt {} {}", p[0], p[1], p[2], uv[0], 1.0 - uv[1]);
            }
            let (a, b, c) = (vertex, vertex + 1, vertex + 2);
            let _ = writeln!(obj, "f {a}/{a} {b}/{b} {c}/{c}");
            vertex += 3;
        }
    }
    write(&png_path, atlas)?;
    write(&mtl_path, mtl.as_bytes())?;
    write(path, obj.as_bytes())?;
    Ok(vec![path.to_path_buf(), mtl_path, png_path])
}

fn pad4(bytes: &mut Vec<u8>) {
    while !bytes.len().is_multiple_of(4) {
        bytes.push(0);
    }
}

fn write_glb(
    path: &Path,
    groups: &[Group],
    atlas: Vec<u8>,
    named: bool,
) -> Result<Vec<std::path::PathBuf>, SimError> {
    let mut root = json::Root::default();
    let mut bin: Vec<u8> = Vec::new();
    let buffer = json::Index::new(0);
    let view =
        |root: &mut json::Root, bin: &mut Vec<u8>, bytes: &[u8], target: Option<json::buffer::Target>| {
            pad4(bin);
            let offset = bin.len();
            bin.extend_from_slice(bytes);
            root.push(json::buffer::View {
                buffer,
                byte_length: USize64::from(bytes.len()),
                byte_offset: Some(USize64::from(offset)),
                byte_stride: None,
                extensions: Default::default(),
                extras: Default::default(),
                name: None,
                target: target.map(Valid),
            })
        };
    let image_view = view(&mut root, &mut bin, &atlas, None);
    let image = root.push(json::Image {
        buffer_view: Some(image_view),
        mime_type: Some(json::image::MimeType("image/png".into())),
        name: None,
        uri: None,
        extensions: Default::default(),
        extras: Default::default(),
    });
    let texture = root.push(json::Texture {
        name: None,
        sampler: None,
        source: image,
        extensions: Default::default(),
        extras: Default::default(),
    });
    let mut materials: BTreeMap<&str, json::Index<json::Material>> = BTreeMap::new();
    for g in groups {
        if materials.contains_key(g.material) {
            continue;
        }
        let mut material = json::Material {
            name: Some(g.material.to_string()),
            ..Default::default()
        };
        material.pbr_metallic_roughness.base_color_texture = Some(json::texture::Info {
            index: texture,
            tex_coord: 0,
            extensions: Default::default(),
            extras: Default::default(),
        });
        material.pbr_metallic_roughness.metallic_factor = json::material::StrengthFactor(0.0);
        materials.insert(g.material, root.push(material));
    }
    let accessor = |root: &mut json::Root,
                    view: json::Index<json::buffer::View>,
                    count: usize,
                    component: json::accessor::ComponentType,
                    kind: json::accessor::Type,
                    bounds: Option<([f32; 3], [f32; 3])>| {
        root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(count),
            component_type: Valid(json::accessor::GenericComponentType(component)),
            extensions: Default::default(),
            extras: Default::default(),
            type_: Valid(kind),
            min: bounds.map(|b| json::Value::from(Vec::from(b.0))),
            max: bounds.map(|b| json::Value::from(Vec::from(b.1))),
            name: None,
            normalized: false,
            sparse: None,
        })
    };
    // One primitive per group; with groups each is its own node, without them one node holds all.
    let mut primitives = Vec::new();
    for g in groups {
        let mut positions = Vec::with_capacity(g.triangles.len() * 36);
        let mut uvs = Vec::with_capacity(g.triangles.len() * 24);
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for t in &g.triangles {
            for (p, uv) in t.positions.iter().zip(&t.uvs) {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                    positions.extend_from_slice(&p[k].to_le_bytes());
                }
                for c in uv {
                    uvs.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        let count = g.triangles.len() * 3;
        let pv = view(
            &mut root,
            &mut bin,
            &positions,
            Some(json::buffer::Target::ArrayBuffer),
        );
        let uv_view = view(&mut root, &mut bin, &uvs, Some(json::buffer::Target::ArrayBuffer));
        let pa = accessor(
            &mut root,
            pv,
            count,
            json::accessor::ComponentType::F32,
            json::accessor::Type::Vec3,
            Some((lo, hi)),
        );
        let ua = accessor(
            &mut root,
            uv_view,
            count,
            json::accessor::ComponentType::F32,
            json::accessor::Type::Vec2,
            None,
        );
        let mut attributes = BTreeMap::new();
        attributes.insert(Valid(json::mesh::Semantic::Positions), pa);
        attributes.insert(Valid(json::mesh::Semantic::TexCoords(0)), ua);
        primitives.push((
            g.name.clone(),
            json::mesh::Primitive {
                attributes,
                extensions: Default::default(),
                extras: Default::default(),
                indices: None,
                material: materials.get(g.material).copied(),
                mode: Valid(json::mesh::Mode::Triangles),
                targets: None,
            },
        ));
    }
    let mut nodes = Vec::new();
    let mut push_mesh = |root: &mut json::Root, name: Option<String>, prims: Vec<json::mesh::Primitive>| {
        let mesh = root.push(json::Mesh {
            extensions: Default::default(),
            extras: Default::default(),
            name: name.clone(),
            primitives: prims,
            weights: None,
        });
        nodes.push(root.push(json::Node {
            mesh: Some(mesh),
            name,
            ..Default::default()
        }));
    };
    if named {
        for (name, p) in primitives {
            push_mesh(&mut root, Some(name), vec![p]);
        }
    } else {
        push_mesh(&mut root, None, primitives.into_iter().map(|(_, p)| p).collect());
    }
    let scene = root.push(json::Scene {
        extensions: Default::default(),
        extras: Default::default(),
        name: None,
        nodes,
    });
    root.scene = Some(scene);
    pad4(&mut bin);
    root.push(json::Buffer {
        byte_length: USize64::from(bin.len()),
        extensions: Default::default(),
        extras: Default::default(),
        name: None,
        uri: None,
    });
    let text = json::serialize::to_string(&root).map_err(|e| io_error(path, e))?;
    let mut text = text.into_bytes();
    while !text.len().is_multiple_of(4) {
        text.push(b' ');
    }
    let length = 12 + 8 + text.len() + 8 + bin.len();
    let glb = gltf::binary::Glb {
        header: gltf::binary::Header {
            magic: *b"glTF",
            version: 2,
            length: u32::try_from(length).map_err(|_| io_error(path, "larger than a GLB can be (4 GiB)"))?,
        },
        json: Cow::Owned(text),
        bin: Some(Cow::Owned(bin)),
    };
    let bytes = glb.to_vec().map_err(|e| io_error(path, e))?;
    write(path, &bytes)?;
    Ok(vec![path.to_path_buf()])
}
