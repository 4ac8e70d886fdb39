//! The simulator's camera as an offscreen render pipeline ([`GpuSceneRenderer`]): the same RGB,
//! metric depth and instance ids as `mnav_sim::render::Renderer`, from the same scene data.
//!
//! A procedural scene becomes triangles (six faces per box, the floor and the ceiling as large
//! quads), a mesh scene keeps its triangles (with their vertex colours and textures, one storage
//! buffer of texels). Every triangle is drawn [`COVER_MARGIN`] larger than its surface and stands
//! for a [`Surface`] (a box, a mesh triangle, the floor or the ceiling); each fragment runs the CPU
//! renderer's own test for its pixel's ray against that surface and discards misses, so coverage,
//! depth, texture coordinates and colours follow the ray caster, and that depth drives the depth
//! test.

use std::sync::Arc;

use mnav_sim::mesh::MeshGeometry;
use mnav_sim::render::{CameraSpec, Frame, FrameRenderer, Pose2, Renderer, eye_height};
use mnav_sim::scene::{CEILING_INSTANCE, Category, FLOOR_INSTANCE, Scene};
use mnav_sim::texture::Look;

use crate::{GpuCompute, GpuError, Result};

/// What one rasterised triangle stands for (see `Surface` in `render.wgsl`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Surface {
    /// Kind, instance, material, texture seed or slot.
    info: [u32; 4],
    a: [f32; 4],
    b: [f32; 4],
    c: [f32; 4],
    colours: [[f32; 4]; 3],
    uv01: [f32; 4],
    uv2: [f32; 4],
}

/// Kinds (`info[0]`), as in the shader.
const BOX: u32 = 0;
const MESH_TRIANGLE: u32 = 1;
const FLOOR: u32 = 2;
const CEILING: u32 = 3;

/// Materials (`info[2]`), as in the shader: the procedural looks of `mnav_sim::texture`, and a
/// mesh's vertex colours or texture.
const PROCEDURAL: u32 = 0;
const VERTEX_COLOUR: u32 = 1;
const TEXTURED: u32 = 2;
const INTERIOR_FLOOR: u32 = 3;
const INTERIOR_CEILING: u32 = 4;
const INTERIOR_WALL: u32 = 5;
const INTERIOR_FURNITURE: u32 = 6;

/// The material code of a procedural look.
fn material(look: Look) -> u32 {
    match look {
        Look::Smooth => PROCEDURAL,
        Look::Floor => INTERIOR_FLOOR,
        Look::Ceiling => INTERIOR_CEILING,
        Look::Wall => INTERIOR_WALL,
        Look::Furniture => INTERIOR_FURNITURE,
    }
}

/// How much larger than its surface every triangle is drawn (metres, in its plane): far more than
/// the rasteriser's sub-pixel snapping at any distance a camera sees in a building, so every pixel
/// the CPU renderer's test accepts gets a fragment; the fragment shader then applies that test.
const COVER_MARGIN: f32 = 0.01;
/// Largest factor by which a sharp corner's offset may exceed the margin (slivers).
const MAX_MITER: f64 = 1000.0;

/// How far the floor and ceiling quads reach past the scene bounds (metres); the outer walls hide
/// everything beyond the bounds from a camera inside.
const PLANE_MARGIN: f32 = 50.0;
/// Near plane (metres): the CPU renderer sees everything in front of the camera; nothing a robot
/// can reach comes this close.
const NEAR: f32 = 1e-3;

/// The camera uniform (see `Camera` in `render.wgsl`).
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CameraUniform {
    position: [f32; 2],
    forward: [f32; 2],
    right: [f32; 2],
    eye: f32,
    focal: f32,
    principal: [f32; 2],
    size: [f32; 2],
    near: f32,
    pad: [f32; 3],
}

/// A texture's place in the texel buffer.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct TextureSlot {
    offset: u32,
    width: u32,
    height: u32,
    pad: u32,
}

/// Render targets of one image size (the textures read back, and a view of each attachment).
struct Targets {
    width: u32,
    height: u32,
    rgb: wgpu::Texture,
    depth: wgpu::Texture,
    instance: wgpu::Texture,
    views: [wgpu::TextureView; 4],
    readback: wgpu::Buffer,
    /// Bytes per row in `readback` (256-aligned).
    row_bytes: u32,
}

/// Colour target formats: packed RGB, camera depth, instance id.
const RGB_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Float;
const INSTANCE_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const ORDER_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// Renders one scene on the GPU; the scene's geometry is uploaded once, in [`Self::new`].
pub struct GpuSceneRenderer {
    gpu: Arc<GpuCompute>,
    pipeline: wgpu::RenderPipeline,
    vertices: wgpu::Buffer,
    vertex_count: u32,
    camera: wgpu::Buffer,
    bind: wgpu::BindGroup,
    targets: Option<Targets>,
    /// The mesh, for the floor the camera stands on ([`MeshGeometry::floor_height`]).
    mesh: Option<Arc<MeshGeometry>>,
}

impl std::fmt::Debug for GpuSceneRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuSceneRenderer")
            .field("adapter", self.gpu.adapter())
            .field("vertices", &self.vertex_count)
            .finish_non_exhaustive()
    }
}

impl GpuSceneRenderer {
    /// Uploads `scene` (boxes, floor and ceiling, or its mesh) to `gpu`.
    pub fn new(gpu: Arc<GpuCompute>, scene: &Scene) -> Result<Self> {
        gpu.check()?;
        let mut geometry = Geometry::default();
        match scene.mesh.as_deref() {
            Some(mesh) => geometry.add_mesh(mesh),
            None => geometry.add_boxes(scene),
        }
        let Geometry {
            vertices,
            surfaces,
            texels,
            slots,
        } = geometry;
        let vertex_count = u32::try_from(vertices.len())
            .map_err(|_| GpuError::Input(format!("{} vertices are too many", vertices.len())))?;
        let vertex_buffer = gpu.buffer(
            "vertices",
            bytemuck::cast_slice(&vertices),
            wgpu::BufferUsages::VERTEX,
        )?;
        let texels = gpu.storage("texels", bytemuck::cast_slice(&texels))?;
        let slots = gpu.storage("texture slots", bytemuck::cast_slice(&slots))?;
        let surfaces = gpu.storage("surfaces", bytemuck::cast_slice(&surfaces))?;
        let device = &gpu.device;
        let camera = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("camera"),
            size: std::mem::size_of::<CameraUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("render"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shaders/render.wgsl").into()),
        });
        let attributes = wgpu::vertex_attr_array![0 => Float32x3];
        let target = |format| {
            Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })
        };
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("render"),
            layout: None,
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<[f32; 3]>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attributes,
                })],
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                // Both sides, as the CPU ray caster.
                cull_mode: None,
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: ORDER_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[target(RGB_FORMAT), target(DEPTH_FORMAT), target(INSTANCE_FORMAT)],
            }),
            multiview_mask: None,
            cache: None,
        });
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("render"),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: camera.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: texels.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: slots.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: surfaces.as_entire_binding(),
                },
            ],
        });
        gpu.check()?;
        Ok(Self {
            gpu,
            pipeline,
            vertices: vertex_buffer,
            vertex_count,
            camera,
            bind,
            targets: None,
            mesh: scene.mesh.clone(),
        })
    }

    /// The device this renderer draws on.
    pub fn gpu(&self) -> &Arc<GpuCompute> {
        &self.gpu
    }

    /// Makes the targets for a `width`×`height` image unless they are there already.
    fn ensure_targets(&mut self, width: u32, height: u32) -> Result<()> {
        let fits = self
            .targets
            .as_ref()
            .is_some_and(|t| t.width == width && t.height == height);
        if !fits {
            let limit = self.gpu.device.limits().max_texture_dimension_2d;
            if width == 0 || height == 0 || width > limit || height > limit {
                return Err(GpuError::Input(format!(
                    "a {width}x{height} image does not fit the adapter (1..={limit} pixels a side)"
                )));
            }
            let device = &self.gpu.device;
            let texture = |label: &str, format, usage| {
                device.create_texture(&wgpu::TextureDescriptor {
                    label: Some(label),
                    size: wgpu::Extent3d {
                        width,
                        height,
                        depth_or_array_layers: 1,
                    },
                    mip_level_count: 1,
                    sample_count: 1,
                    dimension: wgpu::TextureDimension::D2,
                    format,
                    usage,
                    view_formats: &[],
                })
            };
            let colour = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
            let row_bytes = (4 * width).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
            let (rgb, depth, instance, order) = (
                texture("rgb", RGB_FORMAT, colour),
                texture("depth", DEPTH_FORMAT, colour),
                texture("instance", INSTANCE_FORMAT, colour),
                texture("order", ORDER_FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT),
            );
            let views = [&rgb, &depth, &instance, &order].map(|t| t.create_view(&Default::default()));
            self.targets = Some(Targets {
                width,
                height,
                rgb,
                depth,
                instance,
                views,
                readback: device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("frame readback"),
                    size: 3 * u64::from(row_bytes) * u64::from(height),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
                row_bytes,
            });
        }
        Ok(())
    }

    /// Renders the scene from a camera at `pose` into `frame` (resized as needed): what
    /// `mnav_sim::render::Renderer::render` gives, pixel for pixel up to float rounding.
    pub fn render(&mut self, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame) -> Result<()> {
        self.gpu.check()?;
        let (width, height) = (camera.width, camera.height);
        let eye = eye_height(self.mesh.as_deref(), pose, camera);
        let uniform = CameraUniform {
            position: pose.position(),
            forward: pose.forward(),
            right: pose.right(),
            eye,
            focal: camera.focal(),
            principal: camera.principal_point(),
            size: [width as f32, height as f32],
            near: NEAR,
            pad: [0.0; 3],
        };
        self.ensure_targets(width, height)?;
        let Some(targets) = self.targets.as_ref() else {
            return Err(GpuError::Wgpu("render targets missing".into()));
        };
        let (gpu, queue) = (&self.gpu, &self.gpu.queue);
        queue.write_buffer(&self.camera, 0, bytemuck::bytes_of(&uniform));
        let [rgb, depth, instance, order] = &targets.views;
        let cleared_to = |view, clear| {
            Some(wgpu::RenderPassColorAttachment {
                view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(clear),
                    store: wgpu::StoreOp::Store,
                },
            })
        };
        // Depth −1 marks pixels that saw nothing (read back as +inf).
        let nothing_seen = wgpu::Color {
            r: -1.0,
            ..wgpu::Color::TRANSPARENT
        };
        let mut encoder = gpu.device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("render"),
                color_attachments: &[
                    cleared_to(rgb, wgpu::Color::TRANSPARENT),
                    cleared_to(depth, nothing_seen),
                    cleared_to(instance, wgpu::Color::TRANSPARENT),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: order,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.bind, &[]);
            pass.set_vertex_buffer(0, self.vertices.slice(..));
            pass.draw(0..self.vertex_count, 0..1);
        }
        let plane = u64::from(targets.row_bytes) * u64::from(height);
        for (k, texture) in [&targets.rgb, &targets.depth, &targets.instance]
            .into_iter()
            .enumerate()
        {
            encoder.copy_texture_to_buffer(
                texture.as_image_copy(),
                wgpu::TexelCopyBufferInfo {
                    buffer: &targets.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: k as u64 * plane,
                        bytes_per_row: Some(targets.row_bytes),
                        rows_per_image: Some(height),
                    },
                },
                wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
            );
        }
        let bytes = gpu.submit_and_read(encoder, &targets.readback)?;
        let (w, h) = (width as usize, height as usize);
        frame.width = width;
        frame.height = height;
        frame.eye = eye;
        frame.rgb.resize(w * h * 3, 0);
        frame.depth.resize(w * h, 0.0);
        frame.instance.resize(w * h, 0);
        let plane = plane as usize;
        let word = |k: usize, row: usize, col: usize| -> [u8; 4] {
            let at = k * plane + row * targets.row_bytes as usize + 4 * col;
            [bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]
        };
        for row in 0..h {
            for col in 0..w {
                let i = row * w + col;
                let packed = u32::from_le_bytes(word(0, row, col));
                frame.rgb[3 * i..3 * i + 3].copy_from_slice(&packed.to_le_bytes()[..3]);
                let d = f32::from_le_bytes(word(1, row, col));
                frame.depth[i] = if d < 0.0 { f32::INFINITY } else { d };
                frame.instance[i] = u32::from_le_bytes(word(2, row, col));
            }
        }
        Ok(())
    }
}

/// What identifies the scene a renderer was made for.
#[derive(Debug, Clone, PartialEq)]
struct SceneKey {
    name: String,
    boxes: usize,
    /// The mesh's address (only compared).
    mesh: Option<usize>,
}

impl SceneKey {
    fn of(scene: &Scene) -> Self {
        Self {
            name: scene.name.clone(),
            boxes: scene.boxes.len(),
            mesh: scene.mesh.as_ref().map(|m| Arc::as_ptr(m) as usize),
        }
    }
}

/// A [`FrameRenderer`] on the GPU that hands over to the CPU ray caster for good at its first
/// failure (or when asked for another scene than it uploaded), so a robot's camera never stops.
pub struct GpuFrameRenderer {
    gpu: GpuSceneRenderer,
    cpu: Renderer,
    scene: SceneKey,
    failed: bool,
}

impl std::fmt::Debug for GpuFrameRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuFrameRenderer")
            .field("gpu", &self.gpu)
            .field("failed", &self.failed)
            .finish_non_exhaustive()
    }
}

impl GpuFrameRenderer {
    /// Uploads `scene` to `gpu`.
    pub fn new(gpu: Arc<GpuCompute>, scene: &Scene) -> Result<Self> {
        Ok(Self {
            gpu: GpuSceneRenderer::new(gpu, scene)?,
            cpu: Renderer::new(),
            scene: SceneKey::of(scene),
            failed: false,
        })
    }
}

impl FrameRenderer for GpuFrameRenderer {
    fn render_frame(&mut self, scene: &Scene, camera: &CameraSpec, pose: &Pose2, frame: &mut Frame) {
        if !self.failed {
            if SceneKey::of(scene) != self.scene {
                tracing::warn!("GPU renderer asked for another scene than it holds; rendering on the CPU");
                self.failed = true;
            } else {
                match self.gpu.render(camera, pose, frame) {
                    Ok(()) => return,
                    Err(e) => {
                        tracing::warn!("GPU rendering failed ({e}); rendering on the CPU from now on");
                        self.failed = true;
                    }
                }
            }
        }
        self.cpu.render(scene, camera, pose, frame);
    }

    fn backend(&self) -> &'static str {
        if self.failed { "cpu" } else { "gpu" }
    }
}

/// Triangles to rasterise (three vertices each, unindexed) and what each stands for.
#[derive(Default)]
struct Geometry {
    vertices: Vec<[f32; 3]>,
    /// One per triangle.
    surfaces: Vec<Surface>,
    /// Every mesh texture's texels, packed RGB.
    texels: Vec<u32>,
    slots: Vec<TextureSlot>,
}

impl Geometry {
    /// The rectangle `corners` (in order around it) as two triangles standing for `surface`.
    fn quad(&mut self, corners: [[f32; 3]; 4], surface: Surface) {
        for k in [0, 1, 2, 0, 2, 3] {
            self.vertices.push(corners[k]);
        }
        self.surfaces.extend([surface; 2]);
    }

    /// A procedural scene: the floor and ceiling as quads far past the bounds, every box as six
    /// faces enlarged by [`COVER_MARGIN`].
    fn add_boxes(&mut self, scene: &Scene) {
        let (lo, hi) = (scene.bounds.min, scene.bounds.max);
        let (x0, z0, x1, z1) = (
            lo[0] - PLANE_MARGIN,
            lo[1] - PLANE_MARGIN,
            hi[0] + PLANE_MARGIN,
            hi[1] + PLANE_MARGIN,
        );
        for (y, kind, instance, seed, category) in [
            (0.0, FLOOR, FLOOR_INSTANCE, scene.floor_texture, Category::Floor),
            (
                scene.height,
                CEILING,
                CEILING_INSTANCE,
                scene.ceiling_texture,
                Category::Ceiling,
            ),
        ] {
            let surface = Surface {
                info: [kind, instance, material(Look::of(scene.textures, category)), seed],
                a: [y, 0.0, 0.0, 0.0],
                ..Surface::default()
            };
            self.quad([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]], surface);
        }
        let m = COVER_MARGIN;
        for bx in &scene.boxes {
            let ([x0, z0], [x1, z1]) = (bx.footprint.min, bx.footprint.max);
            let surface = Surface {
                info: [
                    BOX,
                    bx.instance,
                    material(Look::of(scene.textures, bx.category)),
                    bx.texture,
                ],
                a: [x0, z0, x1, z1],
                b: [bx.y0, bx.y1, 0.0, 0.0],
                ..Surface::default()
            };
            let (ex0, ex1, ey0, ey1, ez0, ez1) = (x0 - m, x1 + m, bx.y0 - m, bx.y1 + m, z0 - m, z1 + m);
            for x in [x0, x1] {
                self.quad(
                    [[x, ey0, ez0], [x, ey0, ez1], [x, ey1, ez1], [x, ey1, ez0]],
                    surface,
                );
            }
            for z in [z0, z1] {
                self.quad(
                    [[ex0, ey0, z], [ex1, ey0, z], [ex1, ey1, z], [ex0, ey1, z]],
                    surface,
                );
            }
            for y in [bx.y0, bx.y1] {
                self.quad(
                    [[ex0, y, ez0], [ex1, y, ez0], [ex1, y, ez1], [ex0, y, ez1]],
                    surface,
                );
            }
        }
    }

    /// A mesh scene: each triangle enlarged in its plane by [`COVER_MARGIN`], standing for the
    /// triangle itself with its colours, texture coordinates and texture.
    fn add_mesh(&mut self, mesh: &MeshGeometry) {
        for t in mesh.textures() {
            let complete = t.rgb.len() >= 3 * t.width as usize * t.height as usize;
            let (width, height) = if complete { (t.width, t.height) } else { (0, 0) };
            self.slots.push(TextureSlot {
                offset: self.texels.len() as u32,
                width,
                height,
                pad: 0,
            });
            if complete {
                self.texels.extend(
                    t.rgb
                        .chunks_exact(3)
                        .take(width as usize * height as usize)
                        .map(|c| u32::from(c[0]) | (u32::from(c[1]) << 8) | (u32::from(c[2]) << 16)),
                );
            }
        }
        for tri in mesh.triangles() {
            let Some(cover) = enlarged(tri.positions, f64::from(COVER_MARGIN)) else {
                continue; // degenerate: the CPU ray caster never hits it either
            };
            let [p0, p1, p2] = tri.positions;
            let texture = tri.texture.filter(|&i| (i as usize) < self.slots.len());
            let (material, slot) = match texture {
                Some(i) => (TEXTURED, i),
                None => (VERTEX_COLOUR, 0),
            };
            let four = |v: [f32; 3]| [v[0], v[1], v[2], 0.0];
            let [uv0, uv1, uv2] = tri.uvs;
            self.vertices.extend(cover);
            self.surfaces.push(Surface {
                info: [MESH_TRIANGLE, tri.instance, material, slot],
                // The CPU's precomputed edges, in f32 as there.
                a: four(p0),
                b: four(sub(p1, p0)),
                c: four(sub(p2, p0)),
                colours: tri.colours.map(four),
                uv01: [uv0[0], uv0[1], uv1[0], uv1[1]],
                uv2: [uv2[0], uv2[1], 0.0, 0.0],
            });
        }
    }
}

/// The triangle grown by `margin` on every side, in its own plane (each edge moved outwards; the
/// corners where the moved edges meet, capped for slivers); `None` when degenerate.
fn enlarged(p: [[f32; 3]; 3], margin: f64) -> Option<[[f32; 3]; 3]> {
    let p = p.map(|v| v.map(f64::from));
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let unit = |a: [f64; 3]| {
        let n = dot(a, a).sqrt();
        (n > 0.0 && n.is_finite()).then(|| a.map(|x| x / n))
    };
    let normal = unit(cross(sub(p[1], p[0]), sub(p[2], p[0])))?;
    // Outward in-plane normal of the edge from vertex k to k + 1 (the third vertex is inside).
    let outward = |k: usize| -> Option<[f64; 3]> {
        let (a, b, c) = (p[k], p[(k + 1) % 3], p[(k + 2) % 3]);
        let u = unit(cross(sub(b, a), normal))?;
        Some(if dot(u, sub(c, a)) > 0.0 { u.map(|x| -x) } else { u })
    };
    let edges = [outward(0)?, outward(1)?, outward(2)?];
    let mut out = [[0f32; 3]; 3];
    for (k, slot) in out.iter_mut().enumerate() {
        // Vertex k lies on edges k - 1 and k: move it so that both are `margin` farther out.
        let (u, w) = (edges[(k + 2) % 3], edges[k]);
        let scale = (margin / (1.0 + dot(u, w)).max(1e-12)).min(margin * MAX_MITER);
        *slot = [0, 1, 2].map(|i| (p[k][i] + scale * (u[i] + w[i])) as f32);
    }
    Some(out)
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
