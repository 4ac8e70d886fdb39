//! Mesh-scene import: tiny OBJ+MTL and GLB files written by the tests, loaded, rendered, driven in.

// Helpers outside `#[test]` functions panic on purpose too.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use mnav_sim::SimError;
use mnav_sim::mesh::{MeshOptions, UpAxis, load_mesh_scene};
use mnav_sim::render::{CameraSpec, Frame, Pose2, Renderer};
use mnav_sim::robot::RobotSpec;
use mnav_sim::scene::{Category, Scene};

/// The chair texture's (uniform) colour.
const CHAIR_RGB: [u8; 3] = [10, 200, 30];

/// A quad as two triangles' worth of corners, counter-clockwise.
type Quad = [[f32; 3]; 4];

/// The test room in world coordinates: 6 m (x) by 4 m (z), 2.5 m high, and a 0.5 × 1 × 0.8 m chair.
fn room_groups() -> Vec<(&'static str, &'static str, Vec<Quad>)> {
    let (w, d, h) = (6.0, 4.0, 2.5);
    let quad = |a: [f32; 3], b: [f32; 3], c: [f32; 3], e: [f32; 3]| [a, b, c, e];
    let cuboid = |lo: [f32; 3], hi: [f32; 3]| {
        let [x0, y0, z0] = lo;
        let [x1, y1, z1] = hi;
        vec![
            quad([x0, y0, z0], [x0, y0, z1], [x0, y1, z1], [x0, y1, z0]),
            quad([x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]),
            quad([x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]),
            quad([x0, y0, z1], [x0, y1, z1], [x1, y1, z1], [x1, y0, z1]),
            quad([x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1]),
            quad([x0, y0, z0], [x0, y0, z1], [x1, y0, z1], [x1, y0, z0]),
        ]
    };
    vec![
        (
            "floor",
            "floor_mat",
            vec![quad([0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, 0.0, d], [0.0, 0.0, d])],
        ),
        (
            "ceiling",
            "wall_mat",
            vec![quad([0.0, h, 0.0], [w, h, 0.0], [w, h, d], [0.0, h, d])],
        ),
        (
            "wall_south",
            "wall_mat",
            vec![quad([0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, h, 0.0], [0.0, h, 0.0])],
        ),
        (
            "wall_north",
            "wall_mat",
            vec![quad([0.0, 0.0, d], [w, 0.0, d], [w, h, d], [0.0, h, d])],
        ),
        (
            "wall_west",
            "wall_mat",
            vec![quad([0.0, 0.0, 0.0], [0.0, 0.0, d], [0.0, h, d], [0.0, h, 0.0])],
        ),
        (
            "Wall_East",
            "wall_mat",
            vec![quad([w, 0.0, 0.0], [w, 0.0, d], [w, h, d], [w, h, 0.0])],
        ),
        ("chair_1", "chair_mat", cuboid([4.0, 0.0, 1.5], [4.5, 0.8, 2.5])),
    ]
}

/// Writes the room as OBJ + MTL + PNG into `dir`; `to_file` maps world corners to file coordinates.
fn write_room_obj(dir: &Path, name: &str, to_file: impl Fn([f32; 3]) -> [f32; 3]) -> PathBuf {
    let mut obj = String::from("# test room\nmtllib room.mtl\n");
    obj.push_str("vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n");
    let mut v = 0;
    for (group, material, quads) in room_groups() {
        writeln!(obj, "o {group}\nusemtl {material}").unwrap();
        for q in quads {
            for p in q {
                let f = to_file(p);
                writeln!(obj, "v {} {} {}", f[0], f[1], f[2]).unwrap();
            }
            writeln!(obj, "f {}/1 {}/2 {}/3 {}/4", v + 1, v + 2, v + 3, v + 4).unwrap();
            v += 4;
        }
    }
    let path = dir.join(name);
    std::fs::write(&path, obj).unwrap();
    std::fs::write(
        dir.join("room.mtl"),
        "newmtl floor_mat\nKd 0.6 0.5 0.4\n\nnewmtl wall_mat\nKd 0.5 0.5 0.9\n\n\
         newmtl chair_mat\nKd 1 1 1\nmap_Kd textures/chair.png\n",
    )
    .unwrap();
    std::fs::create_dir_all(dir.join("textures")).unwrap();
    image::RgbImage::from_pixel(4, 4, image::Rgb(CHAIR_RGB))
        .save(dir.join("textures/chair.png"))
        .unwrap();
    path
}

/// The room Y-up, shifted by an offset the loader must undo.
fn write_yup(dir: &Path) -> PathBuf {
    write_room_obj(dir, "room.obj", |p| [p[0] + 10.0, p[1] - 1.0, p[2] - 3.0])
}

fn render(scene: &Scene, pose: Pose2) -> (Frame, CameraSpec) {
    let cam = CameraSpec::default();
    let mut frame = Frame::default();
    Renderer::new().render(scene, &cam, &pose, &mut frame);
    (frame, cam)
}

fn instance_id(scene: &Scene, name: &str) -> u32 {
    let mesh = scene.mesh.as_ref().unwrap();
    mesh.instances().iter().find(|i| i.name == name).unwrap().id
}

/// A pixel row whose ray has vertical slope `b` (camera y down per unit depth).
fn row_for_slope(cam: &CameraSpec, b: f32) -> usize {
    (cam.principal_point()[1] + b * cam.focal() - 0.5).round() as usize
}

#[test]
fn obj_room_loads_renders_and_is_textured() {
    let dir = tempfile::tempdir().unwrap();
    let scene = load_mesh_scene(&write_yup(dir.path()), &MeshOptions::default()).unwrap();
    // The walkable floor: the room less the cells its walls touch (one 5 cm cell at each side).
    let cell = mnav_sim::walkable::WalkConfig::default().cell;
    for (got, want) in scene.bounds.min.iter().zip([cell, cell]) {
        assert!((got - want).abs() < 1e-4, "{:?}", scene.bounds);
    }
    for (got, want) in scene.bounds.max.iter().zip([6.0 - cell, 4.0 - cell]) {
        assert!((got - want).abs() < 1e-4, "{:?}", scene.bounds);
    }
    assert!((scene.height - 2.5).abs() < 1e-4);
    assert!(scene.boxes.is_empty());
    let mesh = scene.mesh.as_ref().unwrap();
    assert_eq!(mesh.triangles().len(), (6 + 6) * 2);
    let names: Vec<(&str, u32, Category)> = mesh
        .instances()
        .iter()
        .map(|i| (i.name.as_str(), i.id, i.category))
        .collect();
    assert_eq!(
        names,
        [
            ("floor", 3, Category::Floor),
            ("ceiling", 4, Category::Ceiling),
            ("wall_south", 5, Category::Wall),
            ("wall_north", 6, Category::Wall),
            ("wall_west", 7, Category::Wall),
            ("Wall_East", 8, Category::Wall),
            ("chair_1", 9, Category::Chair),
        ]
    );

    // Facing +x from (2, 2): the image centre sees the chair's west face at x = 4, depth 2 m.
    let pose = Pose2 {
        x: 2.0,
        z: 2.0,
        yaw: 0.0,
    };
    let (frame, cam) = render(&scene, pose);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let centre = (h / 2) * w + w / 2;
    assert!(
        (frame.depth[centre] - 2.0).abs() < 1e-4,
        "{}",
        frame.depth[centre]
    );
    assert_eq!(frame.instance[centre], instance_id(&scene, "chair_1"));
    assert_eq!(&frame.rgb[3 * centre..3 * centre + 3], CHAIR_RGB.as_slice());
    // Above the chair: the east wall at depth 4, coloured by its Kd.
    let above = row_for_slope(&cam, -0.3) * w + w / 2;
    assert!((frame.depth[above] - 4.0).abs() < 1e-4, "{}", frame.depth[above]);
    assert_eq!(frame.instance[above], instance_id(&scene, "Wall_East"));
    assert_eq!(&frame.rgb[3 * above..3 * above + 3], [128, 128, 230].as_slice());
    // The bottom row sees the floor at depth mount height / slope.
    let v = h - 1;
    let b = (v as f32 + 0.5 - cam.principal_point()[1]) / cam.focal();
    let bottom = v * w + w / 2;
    assert!((frame.depth[bottom] - cam.mount_height / b).abs() < 1e-4);
    assert_eq!(frame.instance[bottom], instance_id(&scene, "floor"));
    assert_eq!(&frame.rgb[3 * bottom..3 * bottom + 3], [153, 128, 102].as_slice());
    // A closed room: every pixel hits something, the chair covers a solid patch.
    assert!(frame.depth.iter().all(|d| d.is_finite() && *d > 0.0));
    let chair_pixels = frame
        .instance
        .iter()
        .filter(|&&i| i == instance_id(&scene, "chair_1"))
        .count();
    assert!(chair_pixels > 500, "{chair_pixels}");
}

#[test]
fn z_up_file_in_centimetres_gives_the_same_scene() {
    let dir = tempfile::tempdir().unwrap();
    let yup = load_mesh_scene(&write_yup(dir.path()), &MeshOptions::default()).unwrap();
    // World (x, y, z) = (fx, fz, −fy) for a Z-up file, so the file holds (x, −z, y); in centimetres.
    let zup_path = write_room_obj(dir.path(), "room_zup.obj", |p| {
        [100.0 * p[0] + 500.0, -100.0 * p[2], 100.0 * p[1] + 7.0]
    });
    let options = MeshOptions {
        up: UpAxis::Z,
        scale: 0.01,
        level: None,
    };
    let zup = load_mesh_scene(&zup_path, &options).unwrap();
    for k in 0..2 {
        assert!((yup.bounds.min[k] - zup.bounds.min[k]).abs() < 1e-4);
        assert!((yup.bounds.max[k] - zup.bounds.max[k]).abs() < 1e-4);
    }
    assert!((yup.height - zup.height).abs() < 1e-4);
    let (a, b) = (yup.mesh.as_ref().unwrap(), zup.mesh.as_ref().unwrap());
    for (ia, ib) in a.instances().iter().zip(b.instances()) {
        assert_eq!((ia.id, &ia.name, ia.category), (ib.id, &ib.name, ib.category));
        for k in 0..3 {
            assert!((ia.min[k] - ib.min[k]).abs() < 1e-4 && (ia.max[k] - ib.max[k]).abs() < 1e-4);
        }
    }
    // Loading the Z-up file as Y-up would stand the room on its side.
    let wrong = load_mesh_scene(
        &zup_path,
        &MeshOptions {
            up: UpAxis::Y,
            scale: 0.01,
            level: None,
        },
    )
    .unwrap();
    assert!((wrong.height - 4.0).abs() < 1e-3, "{}", wrong.height);
    let pose = Pose2 {
        x: 1.0,
        z: 1.0,
        yaw: 0.7,
    };
    let (fa, _) = render(&yup, pose);
    let (fb, _) = render(&zup, pose);
    let close = fa
        .depth
        .iter()
        .zip(&fb.depth)
        .filter(|(x, y)| (**x - **y).abs() < 1e-3)
        .count();
    assert!(close as f32 > 0.999 * fa.depth.len() as f32, "{close}");
    let differ = fa
        .instance
        .iter()
        .zip(&fb.instance)
        .filter(|(x, y)| x != y)
        .count();
    assert!(differ < 50, "{differ}");
}

#[test]
fn collision_proxies_block_the_robot_at_the_chair_and_geodesics_go_round() {
    let dir = tempfile::tempdir().unwrap();
    let scene = load_mesh_scene(&write_yup(dir.path()), &MeshOptions::default()).unwrap();
    assert!(!scene.collision.is_empty());
    let robot = RobotSpec::default();
    assert!(!robot.fits(&scene, [4.25, 2.0]), "inside the chair");
    assert!(!robot.fits(&scene, [3.9, 2.0]), "touching the chair");
    assert!(robot.fits(&scene, [2.0, 2.0]), "the free middle");
    assert!(robot.fits(&scene, [3.7, 2.0]));
    assert!(robot.fits(&scene, [4.25, 0.6]), "beside the chair");
    assert!(!robot.fits(&scene, [0.1, 2.0]), "in the west wall");
    // Every proxy is below the ceiling and none is drawn: the renderer sees only triangles.
    assert!(
        scene
            .collision
            .iter()
            .all(|b| b.y0 == 0.0 && b.y1 <= scene.height + 1e-4)
    );
    // The chair's cells are blocked, exactly its footprint and the cells its sides touch.
    let blocked = |p: [f32; 2]| scene.collision.iter().any(|b| b.footprint.contains(p));
    for p in [[4.25, 2.0], [4.02, 1.52], [4.48, 2.48]] {
        assert!(blocked(p), "{p:?} {:?}", scene.collision);
    }
    for p in [[3.92, 2.0], [4.25, 1.42], [4.58, 2.0]] {
        assert!(!blocked(p), "{p:?}");
    }

    let map = mnav_sim::route::robot_geodesics(&scene, &robot);
    let (a, b) = ([3.0, 2.0], [5.5, 2.0]);
    let d = map.distance(a, b).unwrap();
    assert!(d > 2.5 + 0.3, "around the chair, not through it: {d}");
    assert!(d < 4.5, "{d}");
    let path = map.path(a, b).unwrap();
    for p in &path {
        assert!(scene.is_free(*p, robot.radius - 1e-3, robot.height), "{p:?}");
    }

    // Driving straight at the chair collides before reaching it.
    let mut pose = Pose2 {
        x: 3.0,
        z: 2.0,
        yaw: 0.0,
    };
    let mut collided = false;
    for _ in 0..40 {
        collided |= robot.step(&scene, &mut pose, 0.05, 0.0).collided;
    }
    assert!(collided);
    assert!(pose.x <= 4.0 - robot.radius + 1e-3, "{}", pose.x);
}

/// A GLB with a floor quad (dark grey) and a red wall quad on a translated node, built by hand.
fn glb_bytes(magic: &[u8; 4], bad_index: bool) -> Vec<u8> {
    let floor: [[f32; 3]; 4] = [
        [-1.0, 0.0, -2.0],
        [3.0, 0.0, -2.0],
        [3.0, 0.0, 2.0],
        [-1.0, 0.0, 2.0],
    ];
    let wall: [[f32; 3]; 4] = [
        [0.0, 0.0, -2.0],
        [0.0, 0.0, 2.0],
        [0.0, 2.0, 2.0],
        [0.0, 2.0, -2.0],
    ];
    let grey = [[0.2f32, 0.2, 0.2]; 4];
    let red = [[1.0f32, 0.0, 0.0]; 4];
    let last = if bad_index { 9u16 } else { 3 };
    let indices: [u16; 6] = [0, 1, 2, 0, 2, last];
    let mut bin = Vec::new();
    let mut views = Vec::new();
    let mut push = |bytes: Vec<u8>| {
        views.push((bin.len(), bytes.len()));
        bin.extend_from_slice(&bytes);
        while bin.len() % 4 != 0 {
            bin.push(0);
        }
    };
    let vec3 = |v: &[[f32; 3]; 4]| {
        v.iter()
            .flatten()
            .flat_map(|x| x.to_le_bytes())
            .collect::<Vec<u8>>()
    };
    let idx = indices.iter().flat_map(|i| i.to_le_bytes()).collect::<Vec<u8>>();
    push(vec3(&floor));
    push(vec3(&grey));
    push(idx.clone());
    push(vec3(&wall));
    push(vec3(&red));
    push(idx);
    let buffer_views: Vec<String> = views
        .iter()
        .map(|(o, l)| format!(r#"{{"buffer":0,"byteOffset":{o},"byteLength":{l}}}"#))
        .collect();
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0,1]}}],
        "nodes":[{{"name":"floor","mesh":0}},{{"name":"red wall","mesh":1,"translation":[3,0,0]}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"COLOR_0":1}},"indices":2}}]}},
                  {{"primitives":[{{"attributes":{{"POSITION":3,"COLOR_0":4}},"indices":5}}]}}],
        "buffers":[{{"byteLength":{}}}],
        "bufferViews":[{}],
        "accessors":[
          {{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[-1,0,-2],"max":[3,0,2]}},
          {{"bufferView":1,"componentType":5126,"count":4,"type":"VEC3"}},
          {{"bufferView":2,"componentType":5123,"count":6,"type":"SCALAR"}},
          {{"bufferView":3,"componentType":5126,"count":4,"type":"VEC3","min":[0,0,-2],"max":[0,2,2]}},
          {{"bufferView":4,"componentType":5126,"count":4,"type":"VEC3"}},
          {{"bufferView":5,"componentType":5123,"count":6,"type":"SCALAR"}}]}}"#,
        bin.len(),
        buffer_views.join(",")
    );
    let mut json = json.into_bytes();
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(magic);
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    out
}

#[test]
fn glb_with_vertex_colours_loads_and_renders() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("room.glb");
    std::fs::write(&path, glb_bytes(b"glTF", false)).unwrap();
    let scene: Scene = format!("mesh:{}", path.display())
        .parse::<mnav_sim::SceneSource>()
        .unwrap()
        .build()
        .unwrap();
    let mesh = scene.mesh.as_ref().unwrap();
    assert_eq!(mesh.triangles().len(), 4);
    assert_eq!(mesh.instances()[1].name, "red wall");
    assert_eq!(mesh.instances()[1].category, Category::Wall);
    // The floor less the cells of the wall at x = 4 (no ceiling: the level is chosen by open area).
    let cell = mnav_sim::walkable::WalkConfig::default().cell;
    assert!(
        (scene.bounds.max[0] - (4.0 - cell)).abs() < 1e-4,
        "{:?}",
        scene.bounds
    );
    assert!((scene.bounds.max[1] - 4.0).abs() < 1e-4, "{:?}", scene.bounds);
    // The wall node is translated to file x = 3, world x = 4 after the shift; the camera is 3 m away.
    let (frame, cam) = render(
        &scene,
        Pose2 {
            x: 1.0,
            z: 2.0,
            yaw: 0.0,
        },
    );
    let (w, h) = (cam.width as usize, cam.height as usize);
    let centre = (h / 2) * w + w / 2;
    assert!(
        (frame.depth[centre] - 3.0).abs() < 1e-4,
        "{}",
        frame.depth[centre]
    );
    assert_eq!(frame.instance[centre], mesh.instances()[1].id);
    assert_eq!(&frame.rgb[3 * centre..3 * centre + 3], [255, 0, 0].as_slice());
    let bottom = (h - 1) * w + w / 2;
    assert_eq!(frame.instance[bottom], mesh.instances()[0].id);
    // Linear 0.2 shown in display space: 0.2^(1/2.2) ≈ 0.481.
    assert_eq!(&frame.rgb[3 * bottom..3 * bottom + 3], [123, 123, 123].as_slice());
    // No ceiling: looking up sees nothing.
    assert!(frame.depth[w / 2].is_infinite());
    assert_eq!(frame.instance[w / 2], 0);
    assert_eq!(&frame.rgb[3 * (w / 2)..3 * (w / 2) + 3], [0, 0, 0].as_slice());
    // The wall blocks the robot.
    assert!(!RobotSpec::default().fits(&scene, [3.9, 2.0]));
    assert!(RobotSpec::default().fits(&scene, [2.0, 2.0]));
}

fn assert_refused(result: Result<Scene, SimError>, path: &Path, words: &str) -> String {
    let err = result.unwrap_err().to_string();
    assert!(err.contains(&path.display().to_string()), "{err}");
    assert!(err.contains(words), "{err}");
    err
}

#[test]
fn bad_files_are_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let options = MeshOptions::default();
    let d = dir.path();

    let missing = d.join("nowhere.obj");
    assert_refused(load_mesh_scene(&missing, &options), &missing, "cannot read");

    let out_of_range = d.join("range.obj");
    std::fs::write(&out_of_range, "o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n").unwrap();
    assert_refused(
        load_mesh_scene(&out_of_range, &options),
        &out_of_range,
        "out of bounds",
    );

    let no_texture = d.join("notex.obj");
    std::fs::write(
        &no_texture,
        "mtllib notex.mtl\no box\nusemtl m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n",
    )
    .unwrap();
    std::fs::write(
        d.join("notex.mtl"),
        "newmtl m\nKd 1 1 1\nmap_Kd missing_wood.png\n",
    )
    .unwrap();
    let err = assert_refused(
        load_mesh_scene(&no_texture, &options),
        &no_texture,
        "missing_wood.png",
    );
    assert!(err.contains("texture"), "{err}");

    let no_mtl = d.join("nomtl.obj");
    std::fs::write(
        &no_mtl,
        "mtllib gone.mtl\no a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    )
    .unwrap();
    assert_refused(load_mesh_scene(&no_mtl, &options), &no_mtl, "gone.mtl");

    let empty = d.join("points.obj");
    std::fs::write(&empty, "# just points\nv 0 0 0\nv 1 0 0\n").unwrap();
    assert_refused(load_mesh_scene(&empty, &options), &empty, "no triangles");

    let garbage = d.join("garbage.obj");
    std::fs::write(&garbage, "v 0 zero 0\nf 1 2 3\n").unwrap();
    assert_refused(load_mesh_scene(&garbage, &options), &garbage, "OBJ");

    let bad_magic = d.join("magic.glb");
    std::fs::write(&bad_magic, glb_bytes(b"glTX", false)).unwrap();
    assert_refused(load_mesh_scene(&bad_magic, &options), &bad_magic, "magic");

    let bad_index = d.join("index.glb");
    std::fs::write(&bad_index, glb_bytes(b"glTF", true)).unwrap();
    assert_refused(load_mesh_scene(&bad_index, &options), &bad_index, "out of range");

    let bad_json = d.join("broken.gltf");
    std::fs::write(&bad_json, "{\"asset\": ").unwrap();
    assert_refused(load_mesh_scene(&bad_json, &options), &bad_json, "glTF");

    let no_buffer = d.join("nobuf.gltf");
    std::fs::write(
        &no_buffer,
        r#"{"asset":{"version":"2.0"},"buffers":[{"uri":"gone.bin","byteLength":12}]}"#,
    )
    .unwrap();
    assert_refused(load_mesh_scene(&no_buffer, &options), &no_buffer, "gone.bin");

    let unknown = d.join("scene.fbx");
    std::fs::write(&unknown, "x").unwrap();
    assert_refused(
        load_mesh_scene(&unknown, &options),
        &unknown,
        ".obj, .gltf or .glb",
    );

    let bad_scale = MeshOptions {
        up: UpAxis::Y,
        scale: 0.0,
        level: None,
    };
    assert_refused(load_mesh_scene(&out_of_range, &bad_scale), &out_of_range, "scale");
}

/// A 10k-triangle scene: the room plus a grid of small boxes (12 triangles each). Its speed is a
/// benchmark matter; here it must load and leave no pixel unhit from inside the closed room.
#[test]
fn a_ten_thousand_triangle_scene_renders_completely() {
    let dir = tempfile::tempdir().unwrap();
    let mut obj = String::new();
    let mut v = 0;
    let mut cuboid = |obj: &mut String, name: &str, lo: [f32; 3], hi: [f32; 3]| {
        writeln!(obj, "o {name}").unwrap();
        for k in 0..8 {
            let p = [
                if k & 1 == 0 { lo[0] } else { hi[0] },
                if k & 2 == 0 { lo[1] } else { hi[1] },
                if k & 4 == 0 { lo[2] } else { hi[2] },
            ];
            writeln!(obj, "v {} {} {}", p[0], p[1], p[2]).unwrap();
        }
        for f in [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ] {
            writeln!(
                obj,
                "f {} {} {} {}",
                v + f[0] + 1,
                v + f[1] + 1,
                v + f[2] + 1,
                v + f[3] + 1
            )
            .unwrap();
        }
        v += 8;
    };
    let mut triangles = 6 * 12;
    cuboid(&mut obj, "floor", [0.0, -0.1, 0.0], [20.0, 0.0, 20.0]);
    cuboid(&mut obj, "ceiling", [0.0, 2.5, 0.0], [20.0, 2.6, 20.0]);
    cuboid(&mut obj, "wall_s", [0.0, 0.0, -0.1], [20.0, 2.5, 0.0]);
    cuboid(&mut obj, "wall_n", [0.0, 0.0, 20.0], [20.0, 2.5, 20.1]);
    cuboid(&mut obj, "wall_w", [-0.1, 0.0, 0.0], [0.0, 2.5, 20.0]);
    cuboid(&mut obj, "wall_e", [20.0, 0.0, 0.0], [20.1, 2.5, 20.0]);
    let mut n = 0;
    'grid: for i in 0..40 {
        for j in 0..40 {
            if triangles >= 10_000 {
                break 'grid;
            }
            let (x, z) = (0.5 + i as f32 * 0.48, 0.5 + j as f32 * 0.48);
            let h = 0.2 + ((i * 7 + j * 3) % 10) as f32 * 0.2;
            cuboid(&mut obj, &format!("box_{n}"), [x, 0.0, z], [x + 0.2, h, z + 0.2]);
            n += 1;
            triangles += 12;
        }
    }
    let path = dir.path().join("many.obj");
    std::fs::write(&path, obj).unwrap();
    let scene = load_mesh_scene(&path, &MeshOptions::default()).unwrap();
    let mesh = scene.mesh.as_ref().unwrap();
    assert!(mesh.triangles().len() >= 10_000);
    let cam = CameraSpec::default();
    let mut renderer = Renderer::new();
    let mut frame = Frame::default();
    let pose = Pose2 {
        x: 0.25,
        z: 0.25,
        yaw: 0.78,
    };
    renderer.render(&scene, &cam, &pose, &mut frame);
    for k in 0..4 {
        let pose = Pose2 {
            yaw: 0.5 + k as f32 * 0.3,
            ..pose
        };
        renderer.render(&scene, &cam, &pose, &mut frame);
        assert!(frame.depth.iter().all(|d| d.is_finite()));
    }
}

/// A mesh scene is one room: the teach route tours free points instead, and the chair is a goal.
#[test]
fn teach_runs_and_goals_work_in_a_mesh_scene() {
    use mnav_sim::route::{route_planner, teach_route};
    use mnav_sim::teach::{TeachConfig, drive_path, keyframes, record_teach};
    let dir = tempfile::tempdir().unwrap();
    let scene = load_mesh_scene(&write_yup(dir.path()), &MeshOptions::default()).unwrap();
    assert!(scene.rooms.len() <= 1);
    assert!(
        scene
            .goal_objects()
            .iter()
            .any(|(id, _)| *id == instance_id(&scene, "chair_1"))
    );
    let config = TeachConfig {
        camera: CameraSpec {
            width: 64,
            height: 48,
            ..CameraSpec::default()
        },
        ..TeachConfig::default()
    };
    let planner = route_planner(&scene, &config.robot);
    let (start, path) = teach_route(&scene, &planner, &config.robot, 3, 3).unwrap();
    let trajectory = drive_path(&scene, &config.robot, start, &path, config.max_steps);
    let end = *path.last().unwrap();
    let last = trajectory.last().unwrap().position();
    assert!((last[0] - end[0]).hypot(last[1] - end[1]) < 0.1);
    let recording = record_teach(&scene, &keyframes(&trajectory, &config), &config);
    assert!(recording.run.frame_count() >= 3);
    assert!(recording.run.validate().is_ok());
    assert!(recording.run.pairs.iter().all(|p| !p.matches.is_empty()));
}

/// A 9 × 4 m hall, 2.5 m high, whose floor is flat for x < 5, climbs a ramp to 0.2 m by x = 7 and
/// stays there (a raised floor): one level, not flat.
fn write_ramp_obj(dir: &Path) -> PathBuf {
    let (w, d, h, top) = (9.0f32, 4.0f32, 2.5f32, 0.2f32);
    let quads: Vec<(&str, Quad)> = vec![
        (
            "floor",
            [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [5.0, 0.0, d], [0.0, 0.0, d]],
        ),
        (
            "ramp",
            [[5.0, 0.0, 0.0], [7.0, top, 0.0], [7.0, top, d], [5.0, 0.0, d]],
        ),
        (
            "platform",
            [[7.0, top, 0.0], [w, top, 0.0], [w, top, d], [7.0, top, d]],
        ),
        ("ceiling", [[0.0, h, 0.0], [w, h, 0.0], [w, h, d], [0.0, h, d]]),
        (
            "wall_south",
            [[0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, h, 0.0], [0.0, h, 0.0]],
        ),
        ("wall_north", [[0.0, 0.0, d], [w, 0.0, d], [w, h, d], [0.0, h, d]]),
        (
            "wall_west",
            [[0.0, 0.0, 0.0], [0.0, 0.0, d], [0.0, h, d], [0.0, h, 0.0]],
        ),
        ("wall_east", [[w, 0.0, 0.0], [w, 0.0, d], [w, h, d], [w, h, 0.0]]),
    ];
    let mut obj = String::from("# a hall with a ramp up to a raised floor\n");
    for (v, (group, q)) in quads.iter().enumerate() {
        writeln!(obj, "o {group}").unwrap();
        for p in q {
            writeln!(obj, "v {} {} {}", p[0], p[1], p[2]).unwrap();
        }
        let v = 4 * v + 1;
        writeln!(obj, "f {} {} {} {}", v, v + 1, v + 2, v + 3).unwrap();
    }
    let path = dir.join("ramp.obj");
    std::fs::write(&path, obj).unwrap();
    path
}

#[test]
fn the_camera_stands_on_the_local_floor_up_a_ramp() {
    use mnav_sim::oracle::{View, oracle_matches};
    use mnav_sim::render::camera_to_world;
    let dir = tempfile::tempdir().unwrap();
    let scene = load_mesh_scene(&write_ramp_obj(dir.path()), &MeshOptions::default()).unwrap();
    // The flat part is the larger, so the level's height is its floor's.
    assert!(scene.floor_height([2.0, 2.0]).abs() < 1e-6);
    assert!((scene.floor_height([8.0, 2.0]) - 0.2).abs() < 1e-3);
    // Half way up (a cell's surface is the highest the ramp reaches in it: 2.5 mm up the slope).
    let half = scene.floor_height([6.0, 2.0]);
    assert!((0.099..0.104).contains(&half), "{half}");

    // On the raised floor the camera is its mount height above it: the floor straight ahead and
    // down is where a 0.4 m mount puts it, not 0.2 m nearer.
    let cam = CameraSpec::default();
    let on_top = Pose2 {
        x: 8.0,
        z: 2.0,
        yaw: 0.0,
    };
    let (frame, _) = render(&scene, on_top);
    assert!((frame.eye - 0.6).abs() < 1e-3, "{}", frame.eye);
    let v = cam.height - 1;
    let b = (v as f32 + 0.5 - cam.principal_point()[1]) / cam.focal();
    let z = frame.depth[(v * cam.width + cam.width / 2) as usize];
    assert!(
        (z - 0.4 / b).abs() < 0.01 * z,
        "depth {z}, a 0.4 m mount gives {}",
        0.4 / b
    );
    let below = frame.pointmap(&cam);
    let w = camera_to_world(
        &on_top,
        frame.eye,
        &below.get(mnav_core::Pixel::new(cam.width / 2, v)).unwrap(),
    );
    assert!(
        (w[1] - 0.2).abs() < 1e-3,
        "the floor ahead lies on the raised floor: {w:?}"
    );

    // The oracle lifts each view with its own eye: a view from the ramp matches one from the flat
    // part behind it, every match the same world point seen from both (with one eye for both, most
    // of the ramp view's pixels land where the other view sees another depth: 1,986 of 4,552 kept).
    let from_flat = Pose2 {
        x: 2.5,
        z: 2.0,
        yaw: 0.0,
    };
    let on_ramp = Pose2 {
        x: 6.0,
        z: 1.8,
        yaw: 0.1,
    };
    let (fa, _) = render(&scene, from_flat);
    let (fb, _) = render(&scene, on_ramp);
    assert!((fb.eye - fa.eye - half).abs() < 1e-6);
    let view = |frame, pose| View {
        frame,
        pose,
        camera: cam,
    };
    let matches = oracle_matches(&view(&fb, on_ramp), &view(&fa, from_flat), 4);
    assert!(matches.len() > 4000, "{} matches of 4,800 pixels", matches.len());
    // Both pixels lifted with their own depth and eye are the same point up to pixel rounding, with
    // no height between them (one eye for both would put the ramp's 0.1 m there).
    let (pa, pb) = (fa.pointmap(&cam), fb.pointmap(&cam));
    let mut rise: Vec<f32> = matches
        .iter()
        .map(|(b, a)| {
            let wa = camera_to_world(&from_flat, fa.eye, &pa.get(*a).unwrap());
            let wb = camera_to_world(&on_ramp, fb.eye, &pb.get(*b).unwrap());
            wb[1] - wa[1]
        })
        .collect();
    rise.sort_by(f32::total_cmp);
    let rise = rise[rise.len() / 2];
    assert!(rise.abs() < 0.01, "median height difference {rise}");

    // The ramp joins the two floors: the robot drives up it and the goal region of a point on the
    // raised floor holds that floor's pixels.
    let robot = RobotSpec::default();
    let map = mnav_sim::route::robot_geodesics(&scene, &robot);
    let d = map.distance([2.0, 2.0], [8.0, 2.0]).unwrap();
    assert!((6.0..6.2).contains(&d), "{d}");
    let mut pose = from_flat;
    for _ in 0..110 {
        robot.step(&scene, &mut pose, 0.05, 0.0);
    }
    assert!(pose.x > 7.5, "drove up the ramp: {pose:?}");
    let recording = mnav_sim::teach::TeachRecording {
        poses: vec![on_ramp],
        frames: vec![fb.clone()],
        ..Default::default()
    };
    let config = mnav_sim::teach::TeachConfig::default();
    let goal = [7.8, 2.0];
    let floor = scene.floor_height(goal);
    let region = mnav_sim::navigation::goal_region(&recording, &config, goal, floor, None).unwrap();
    assert!(region.pixels.len() > 50, "{} pixels", region.pixels.len());
    assert!(
        mnav_sim::navigation::goal_region(&recording, &config, goal, 0.0, None)
            .is_none_or(|g| g.pixels.is_empty()),
        "with the level's height the raised floor is not floor"
    );
}
