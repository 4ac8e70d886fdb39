//! The GPU render pipeline against the CPU renderer on the software adapter: same scenes, same
//! poses; depth within 1 mm, instance ids identical (on mesh scenes, except where a pixel's ray
//! meets two surfaces at the same depth), colours within rounding.
//!
//! Needs a software Vulkan or GL adapter (`mesa-vulkan-drivers`; `.ci/run` installs it) and fails
//! without one rather than pass vacuously.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, OnceLock};

use mnav_gpu::{AdapterChoice, GpuCompute, GpuSceneRenderer};
use mnav_sim::SceneSource;
use mnav_sim::geodesic::GeodesicMap;
use mnav_sim::mesh::{MeshGeometry, MeshInstance, MeshTexture, MeshTriangle};
use mnav_sim::render::{CameraSpec, Frame, Pose2, Renderer};
use mnav_sim::scene::{Category, Rect, Scene};

fn gpu() -> Arc<GpuCompute> {
    static GPU: OnceLock<Arc<GpuCompute>> = OnceLock::new();
    GPU.get_or_init(|| {
        Arc::new(
            GpuCompute::new(AdapterChoice::Software)
                .expect("a software wgpu adapter (install mesa-vulkan-drivers)"),
        )
    })
    .clone()
}

/// How two renders of one view differ.
#[derive(Debug, Default)]
struct Difference {
    pixels: usize,
    /// Largest depth difference where both saw a surface (metres).
    max_depth: f32,
    /// Pixels where one saw a surface and the other did not.
    coverage: usize,
    instance: usize,
    /// Of those, pixels where both depths agree within 1e-5 relative: rays through a line where
    /// two surfaces meet (a wall's foot on the floor), which the two sides' float rounding (GPU
    /// division is not correctly rounded) resolves either way.
    instance_ties: usize,
    /// Sum and maximum of per-channel colour differences.
    rgb_sum: u64,
    rgb_max: u8,
    /// Pixels with a channel more than 2 levels apart.
    rgb_far: usize,
}

fn compare(cpu: &Frame, gpu: &Frame) -> Difference {
    assert_eq!((cpu.width, cpu.height), (gpu.width, gpu.height));
    let mut d = Difference {
        pixels: cpu.depth.len(),
        ..Difference::default()
    };
    for i in 0..cpu.depth.len() {
        let (a, b) = (cpu.depth[i], gpu.depth[i]);
        if a.is_finite() != b.is_finite() {
            d.coverage += 1;
        } else if a.is_finite() {
            d.max_depth = d.max_depth.max((a - b).abs());
        }
        if cpu.instance[i] != gpu.instance[i] {
            d.instance += 1;
            d.instance_ties += usize::from((a - b).abs() <= 1e-5 * a.abs());
            if std::env::var_os("MNAV_RENDER_DEBUG").is_some() {
                eprintln!(
                    "pixel ({}, {}): cpu {} at {} / gpu {} at {}",
                    i % cpu.width as usize,
                    i / cpu.width as usize,
                    cpu.instance[i],
                    cpu.depth[i],
                    gpu.instance[i],
                    gpu.depth[i]
                );
            }
        }
        let mut far = false;
        for k in 0..3 {
            let diff = cpu.rgb[3 * i + k].abs_diff(gpu.rgb[3 * i + k]);
            d.rgb_sum += u64::from(diff);
            d.rgb_max = d.rgb_max.max(diff);
            far |= diff > 2;
        }
        d.rgb_far += usize::from(far);
    }
    d
}

/// Procedural scenes: every instance id identical. Mesh scenes (`ties`): identical except on exact
/// ties, at most one pixel in a thousand.
fn assert_parity(d: &Difference, what: &str, ties: bool) {
    assert_eq!(d.coverage, 0, "{what}: coverage differs: {d:?}");
    assert!(
        d.max_depth <= 1e-3,
        "{what}: depth differs by more than 1 mm: {d:?}"
    );
    if ties {
        assert_eq!(d.instance, d.instance_ties, "{what}: instance ids differ: {d:?}");
        assert!(d.instance * 1000 <= d.pixels, "{what}: too many ties: {d:?}");
    } else {
        assert_eq!(d.instance, 0, "{what}: instance ids differ: {d:?}");
    }
    // Colours come from the same formulas in f32; the GPU may round the odd texel differently.
    let mean = d.rgb_sum as f64 / (3 * d.pixels) as f64;
    assert!(mean < 0.05, "{what}: mean colour difference {mean}: {d:?}");
    assert!(d.rgb_far * 1000 <= d.pixels, "{what}: {d:?}");
}

/// Poses in free space of a procedural house: each room's centre, facing four ways, and a few
/// points near walls facing along and into them.
fn poses(scene: &Scene) -> Vec<Pose2> {
    let geodesics = GeodesicMap::new(scene.bounds, &scene.obstacle_footprints(0.5), 0.2);
    let mut out = Vec::new();
    for (r, room) in scene.rooms.iter().enumerate() {
        let c = [
            (room.rect.min[0] + room.rect.max[0]) / 2.0,
            (room.rect.min[1] + room.rect.max[1]) / 2.0,
        ];
        for k in 0..4 {
            let yaw = 0.37 + r as f32 * 0.11 + k as f32 * std::f32::consts::FRAC_PI_2;
            for offset in [[0.0, 0.0], [0.7, -0.4], [-0.9, 0.6]] {
                let p = [c[0] + offset[0], c[1] + offset[1]];
                if geodesics.is_free(p) {
                    out.push(Pose2 {
                        x: p[0],
                        z: p[1],
                        yaw,
                    });
                }
            }
        }
    }
    out
}

#[test]
fn procedural_houses_render_alike_on_gpu_and_cpu() {
    let camera = CameraSpec::default();
    let mut cpu = Renderer::new();
    let (mut want, mut got) = (Frame::default(), Frame::default());
    let mut views = 0;
    // Both texture styles: the interior (default) and the smooth one.
    for name in [
        "procedural:3:medium",
        "procedural:10004:small",
        "procedural:7:small?textures=smooth",
    ] {
        let scene = name.parse::<SceneSource>().unwrap().build().unwrap();
        let mut renderer = GpuSceneRenderer::new(gpu(), &scene).unwrap();
        for pose in poses(&scene) {
            cpu.render(&scene, &camera, &pose, &mut want);
            renderer.render(&camera, &pose, &mut got).unwrap();
            assert_parity(&compare(&want, &got), &format!("{name} at {pose:?}"), false);
            views += 1;
        }
    }
    assert!(views >= 20, "only {views} views");
}

#[test]
fn other_image_sizes_and_fields_of_view_render_alike() {
    let scene = "procedural:5:small"
        .parse::<SceneSource>()
        .unwrap()
        .build()
        .unwrap();
    let pose = poses(&scene)[0];
    let mut renderer = GpuSceneRenderer::new(gpu(), &scene).unwrap();
    let (mut want, mut got) = (Frame::default(), Frame::default());
    for camera in [
        CameraSpec {
            width: 97,
            height: 61,
            hfov_degrees: 90.0,
            mount_height: 0.3,
        },
        CameraSpec {
            width: 512,
            height: 384,
            hfov_degrees: 120.0,
            mount_height: 1.31,
        },
    ] {
        Renderer::new().render(&scene, &camera, &pose, &mut want);
        renderer.render(&camera, &pose, &mut got).unwrap();
        assert_eq!((got.width, got.height), (camera.width, camera.height));
        assert_parity(&compare(&want, &got), &format!("{camera:?}"), false);
    }
    let too_big = CameraSpec {
        width: 1 << 20,
        ..CameraSpec::default()
    };
    let err = renderer.render(&too_big, &pose, &mut got).unwrap_err();
    assert!(err.to_string().contains("does not fit"), "{err}");
}

/// A mesh scene built in memory: a room of textured and vertex-coloured triangles and a box.
fn mesh_scene() -> Scene {
    let checker = MeshTexture {
        width: 4,
        height: 3,
        rgb: (0..12u8)
            .flat_map(|i| {
                if i % 2 == 0 {
                    [250, 240, 230]
                } else {
                    [20, 60, 200]
                }
            })
            .collect(),
    };
    let (w, d, h) = (6.0f32, 4.0f32, 2.5f32);
    let mut triangles = Vec::new();
    let mut quad = |c: [[f32; 3]; 4], instance: u32, textured: bool, colour: [f32; 3]| {
        let uvs = [[0.0, 0.0], [2.0, 0.0], [2.0, 1.5], [0.0, 1.5]];
        for idx in [[0, 1, 2], [0, 2, 3]] {
            triangles.push(MeshTriangle {
                positions: idx.map(|k| c[k]),
                colours: [colour, [colour[1], colour[2], colour[0]], [1.0, 1.0, 1.0]],
                uvs: idx.map(|k| uvs[k]),
                texture: textured.then_some(0),
                instance,
            });
        }
    };
    quad(
        [[0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, 0.0, d], [0.0, 0.0, d]],
        1,
        true,
        [1.0; 3],
    );
    quad(
        [[0.0, h, 0.0], [w, h, 0.0], [w, h, d], [0.0, h, d]],
        2,
        false,
        [0.9, 0.9, 0.8],
    );
    quad(
        [[0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, h, 0.0], [0.0, h, 0.0]],
        10,
        true,
        [0.8, 0.5, 0.3],
    );
    quad(
        [[0.0, 0.0, d], [w, 0.0, d], [w, h, d], [0.0, h, d]],
        11,
        false,
        [0.2, 0.7, 0.4],
    );
    quad(
        [[0.0, 0.0, 0.0], [0.0, 0.0, d], [0.0, h, d], [0.0, h, 0.0]],
        12,
        true,
        [0.6, 0.6, 0.9],
    );
    quad(
        [[w, 0.0, 0.0], [w, 0.0, d], [w, h, d], [w, h, 0.0]],
        13,
        false,
        [0.9, 0.3, 0.3],
    );
    // A chair-sized box, its faces textured.
    let (x0, x1, z0, z1, top) = (4.0, 4.5, 1.5, 2.5, 0.8);
    quad(
        [[x0, 0.0, z0], [x0, 0.0, z1], [x0, top, z1], [x0, top, z0]],
        20,
        true,
        [1.0; 3],
    );
    quad(
        [[x1, 0.0, z0], [x1, top, z0], [x1, top, z1], [x1, 0.0, z1]],
        20,
        true,
        [1.0; 3],
    );
    quad(
        [[x0, 0.0, z0], [x1, 0.0, z0], [x1, top, z0], [x0, top, z0]],
        20,
        true,
        [1.0; 3],
    );
    quad(
        [[x0, 0.0, z1], [x0, top, z1], [x1, top, z1], [x1, 0.0, z1]],
        20,
        true,
        [1.0; 3],
    );
    quad(
        [[x0, top, z0], [x1, top, z0], [x1, top, z1], [x0, top, z1]],
        20,
        false,
        [0.1, 0.8, 0.2],
    );
    let instances = vec![MeshInstance {
        id: 20,
        name: "chair_1".into(),
        category: Category::Chair,
        min: [x0, 0.0, z0],
        max: [x1, top, z1],
    }];
    Scene {
        name: "mesh-test".into(),
        bounds: Rect::new(0.0, 0.0, w, d),
        height: h,
        boxes: Vec::new(),
        rooms: Vec::new(),
        doors: Vec::new(),
        floor_texture: 0,
        ceiling_texture: 0,
        textures: mnav_sim::texture::TextureStyle::default(),
        mesh: Some(Arc::new(MeshGeometry::new(triangles, vec![checker], instances))),
        collision: Vec::new(),
    }
}

#[test]
fn mesh_scenes_render_alike_on_gpu_and_cpu() {
    let scene = mesh_scene();
    let camera = CameraSpec::default();
    let mut renderer = GpuSceneRenderer::new(gpu(), &scene).unwrap();
    let (mut want, mut got) = (Frame::default(), Frame::default());
    for (x, z, yaw) in [
        (1.0, 1.0, 0.3),
        (3.0, 2.0, 0.0),
        (2.5, 3.2, -1.2),
        (5.2, 0.8, 2.4),
    ] {
        let pose = Pose2 { x, z, yaw };
        Renderer::new().render(&scene, &camera, &pose, &mut want);
        renderer.render(&camera, &pose, &mut got).unwrap();
        assert!(
            want.instance.contains(&20) || (x, z) != (3.0, 2.0),
            "the chair is in view"
        );
        assert_parity(&compare(&want, &got), &format!("mesh at {pose:?}"), true);
    }
}

#[test]
fn a_camera_up_a_ramp_stands_on_the_local_floor_on_the_gpu_too() {
    // A 9 × 4 m hall whose floor climbs 0.2 m between x = 5 and 7, loaded as a mesh file.
    let corners: [[f32; 3]; 8] = [
        [0.0, 0.0, 0.0],
        [5.0, 0.0, 0.0],
        [7.0, 0.2, 0.0],
        [9.0, 0.2, 0.0],
        [0.0, 0.0, 4.0],
        [5.0, 0.0, 4.0],
        [7.0, 0.2, 4.0],
        [9.0, 0.2, 4.0],
    ];
    let mut obj = String::from("o floor\n");
    for c in corners {
        obj.push_str(&format!("v {} {} {}\n", c[0], c[1], c[2]));
    }
    obj.push_str("f 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\no ceiling\nv 0 2.5 0\nv 9 2.5 0\nv 9 2.5 4\nv 0 2.5 4\nf 9 10 11 12\n");
    obj.push_str("o walls\nv 0 0 0\nv 9 0 0\nv 9 2.5 0\nv 0 2.5 0\nv 0 0 4\nv 9 0 4\nv 9 2.5 4\nv 0 2.5 4\n");
    obj.push_str("f 13 14 15 16\nf 17 18 19 20\nf 13 17 20 16\nf 14 18 19 15\n");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ramp.obj");
    std::fs::write(&path, obj).unwrap();
    let scene = mnav_sim::mesh::load_mesh_scene(&path, &Default::default()).unwrap();
    let camera = CameraSpec::default();
    let mut renderer = GpuSceneRenderer::new(gpu(), &scene).unwrap();
    let (mut want, mut got) = (Frame::default(), Frame::default());
    for (x, z, yaw) in [(6.0, 2.0, 0.1), (8.0, 1.5, 3.0), (2.0, 2.0, 0.0)] {
        let pose = Pose2 { x, z, yaw };
        Renderer::new().render(&scene, &camera, &pose, &mut want);
        renderer.render(&camera, &pose, &mut got).unwrap();
        assert_eq!(got.eye, want.eye, "{pose:?}");
        assert_eq!(want.eye, scene.eye_height(&pose, &camera));
        assert_eq!(
            want.eye > 0.45,
            x > 5.0,
            "up the ramp the eye rises: {}",
            want.eye
        );
        assert_parity(&compare(&want, &got), &format!("ramp at {pose:?}"), true);
    }
}

#[test]
fn the_frame_renderer_draws_on_the_gpu_and_hands_over_to_the_cpu() {
    use mnav_gpu::GpuFrameRenderer;
    use mnav_sim::render::FrameRenderer;
    let scene = "procedural:5:small"
        .parse::<SceneSource>()
        .unwrap()
        .build()
        .unwrap();
    let other = "procedural:6:small"
        .parse::<SceneSource>()
        .unwrap()
        .build()
        .unwrap();
    let camera = CameraSpec::default();
    let pose = poses(&scene)[0];
    let mut renderer = GpuFrameRenderer::new(gpu(), &scene).unwrap();
    let (mut want, mut got) = (Frame::default(), Frame::default());
    renderer.render_frame(&scene, &camera, &pose, &mut got);
    assert_eq!(renderer.backend(), "gpu");
    Renderer::new().render(&scene, &camera, &pose, &mut want);
    assert_parity(&compare(&want, &got), "frame renderer", false);
    // Another scene than the one uploaded: drawn right, by the CPU, from then on.
    let pose = poses(&other)[0];
    renderer.render_frame(&other, &camera, &pose, &mut got);
    assert_eq!(renderer.backend(), "cpu");
    Renderer::new().render(&other, &camera, &pose, &mut want);
    assert_eq!(want, got);
}
