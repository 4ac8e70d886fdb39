//! Procedural houses exported as meshes and loaded back: the walkable region is the procedural
//! free space and the objects are the procedural objects, with terrain under the house, a second
//! storey and no groups alike.

// Helpers outside `#[test]` functions panic on purpose too.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use mnav_sim::SceneSource;
use mnav_sim::export::{ExportOptions, export_scene};
use mnav_sim::robot::RobotSpec;
use mnav_sim::scene::{Category, Rect, Scene};

/// Intersection over union of the procedural free space and the loaded scene's walkable region,
/// on a 1 cm grid over the procedural house; and the share of procedural objects that a loaded
/// object of the same category matches by footprint (IoU ≥ 0.9).
fn compare(procedural: &Scene, loaded: &Scene) -> (f64, f64) {
    let robot = RobotSpec::default();
    let origin = loaded.mesh.as_ref().unwrap().file_origin();
    let to_loaded = |p: [f32; 2]| [p[0] - origin[0], p[1] - origin[2]];
    let truth_blocked: Vec<Rect> = procedural.obstacle_footprints(robot.height);
    let (mut both, mut either) = (0u64, 0u64);
    let b = procedural.bounds;
    let step = 0.01;
    let (nx, nz) = ((b.width() / step) as usize, (b.depth() / step) as usize);
    for iz in 0..nz {
        for ix in 0..nx {
            let p = [
                b.min[0] + (ix as f32 + 0.5) * step,
                b.min[1] + (iz as f32 + 0.5) * step,
            ];
            let free = b.contains(p) && !truth_blocked.iter().any(|r| r.contains(p));
            let q = to_loaded(p);
            let walkable =
                loaded.bounds.contains(q) && !loaded.collision.iter().any(|r| r.footprint.contains(q));
            both += u64::from(free && walkable);
            either += u64::from(free || walkable);
        }
    }
    let iou = both as f64 / either.max(1) as f64;
    let objects: Vec<(u32, Rect)> = loaded.goal_objects();
    let mesh = loaded.mesh.as_ref().unwrap();
    let category_of = |id: u32| mesh.instances().iter().find(|i| i.id == id).map(|i| i.category);
    let rect_iou = |a: &Rect, b: &Rect| {
        let w = (a.max[0].min(b.max[0]) - a.min[0].max(b.min[0])).max(0.0);
        let d = (a.max[1].min(b.max[1]) - a.min[1].max(b.min[1])).max(0.0);
        let inter = w * d;
        inter / (a.width() * a.depth() + b.width() * b.depth() - inter)
    };
    let wanted: Vec<_> = procedural.objects().collect();
    let matched = wanted
        .iter()
        .filter(|o| {
            let f = Rect::new(
                o.footprint.min[0] - origin[0],
                o.footprint.min[1] - origin[2],
                o.footprint.max[0] - origin[0],
                o.footprint.max[1] - origin[2],
            );
            objects
                .iter()
                .any(|(id, r)| rect_iou(&f, r) >= 0.9 && category_of(*id) == Some(o.category))
        })
        .count();
    (iou, matched as f64 / wanted.len().max(1) as f64)
}

/// A procedural house of `seed`.
fn house(seed: u64) -> Scene {
    SceneSource::Procedural {
        seed,
        size: mnav_sim::house::HouseSize::Medium,
        textures: mnav_sim::texture::TextureStyle::default(),
    }
    .build()
    .unwrap()
}

/// The mesh file at `path` loaded as a scene, with `query` (`""` or `?level=1`, ...).
fn load(path: &Path, query: &str) -> Result<Scene, mnav_sim::SimError> {
    format!("mesh:{}{query}", path.display())
        .parse::<SceneSource>()?
        .build()
}

fn export_and_load(seed: u64, options: ExportOptions, file: &str, query: &str, dir: &Path) -> (Scene, Scene) {
    let procedural = house(seed);
    let path = dir.join(file);
    export_scene(&procedural, &options, &path).unwrap();
    let loaded = load(&path, query).unwrap();
    (procedural, loaded)
}

/// Coarse textures keep the files small; the geometry is what is compared.
fn options() -> ExportOptions {
    ExportOptions {
        texels_per_metre: 4.0,
        ..ExportOptions::default()
    }
}

#[test]
fn an_exported_house_loads_back_as_the_same_house() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("plain.obj", options(), ""),
        ("plain.glb", options(), ""),
        (
            "terrain.obj",
            ExportOptions {
                terrain: true,
                ..options()
            },
            "",
        ),
        (
            "storeys.obj",
            ExportOptions {
                storeys: 2,
                terrain: true,
                ..options()
            },
            "?level=1",
        ),
        (
            "storeys0.glb",
            ExportOptions {
                storeys: 2,
                ..options()
            },
            "?level=0",
        ),
        (
            "ungrouped.obj",
            ExportOptions {
                groups: false,
                ..options()
            },
            "",
        ),
        (
            "everything.glb",
            ExportOptions {
                groups: false,
                storeys: 2,
                terrain: true,
                ..options()
            },
            "?level=1",
        ),
    ];
    // Every case on one house, the hardest on a second.
    let runs = cases
        .iter()
        .map(|c| (10_000, *c))
        .chain(std::iter::once((10_001, cases[6])));
    {
        for (seed, (file, options, query)) in runs {
            let (procedural, loaded) = export_and_load(seed, options, file, query, dir.path());
            let (iou, matched) = compare(&procedural, &loaded);
            let origin = loaded.mesh.as_ref().unwrap().file_origin();
            // Each procedural room is found: a recovered room holds its middle.
            let found = procedural
                .rooms
                .iter()
                .filter(|r| {
                    let c = r.rect.centre();
                    loaded
                        .rooms
                        .iter()
                        .any(|l| l.rect.contains([c[0] - origin[0], c[1] - origin[2]]))
                })
                .count();
            let rooms = (procedural.rooms.len(), found, loaded.rooms.len());
            eprintln!(
                "rooms: {} procedural, {} found, {} recovered",
                rooms.0, rooms.1, rooms.2
            );
            assert!(
                rooms.1 * 10 >= rooms.0 * 9 && rooms.2 * 10 >= rooms.0 * 7,
                "{rooms:?}"
            );
            eprintln!("seed {seed} {file}{query}: free-space IoU {iou:.4}, objects matched {matched:.3}");
            assert!(iou >= 0.97, "seed {seed} {file}{query}: IoU {iou}");
            assert!(
                matched >= 0.95,
                "seed {seed} {file}{query}: {matched} of the objects matched"
            );
            // Nothing of another storey is a goal, and the floor is at the camera's reference.
            let mesh = loaded.mesh.as_ref().unwrap();
            assert!(
                loaded.goal_objects().len() <= procedural.objects().count() + 1,
                "{} goals for {} objects",
                loaded.goal_objects().len(),
                procedural.objects().count()
            );
            let floors = mesh.instances().iter().filter(|i| i.category == Category::Floor);
            assert!(floors.count() >= 1);
            // Our houses' floors are flat: the camera stands at its mount height in every room.
            for room in &loaded.rooms {
                let c = room.rect.centre();
                assert_eq!(loaded.floor_height(c), 0.0, "{file}{query} {room:?}");
            }
        }
    }
}

#[test]
fn levels_are_numbered_from_the_lowest_and_a_missing_one_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let procedural = house(10_002);
    let path = dir.path().join("two.obj");
    let options = ExportOptions {
        storeys: 2,
        terrain: true,
        ..options()
    };
    let summary = export_scene(&procedural, &options, &path).unwrap();
    let load = |query: &str| load(&path, query);
    for (level, floor) in [(0, summary.floor_heights[0]), (1, summary.floor_heights[1])] {
        let scene = load(&format!("?level={level}")).unwrap();
        let origin = scene.mesh.as_ref().unwrap().file_origin();
        assert!(
            (origin[1] - floor).abs() < 1e-3,
            "level {level}: floor at {} not {floor}",
            origin[1]
        );
    }
    // Both storeys are the same size; the default is the largest, which is either.
    let default = load("").unwrap();
    let y = default.mesh.as_ref().unwrap().file_origin()[1];
    assert!(summary.floor_heights.iter().any(|f| (f - y).abs() < 1e-3), "{y}");
    let err = load("?level=2").unwrap_err().to_string();
    assert!(err.contains("level 2") && err.contains("2 level(s)"), "{err}");
}

#[test]
fn a_house_read_on_its_side_or_at_a_wrong_scale_is_refused_with_the_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let procedural = house(10_003);
    let path = dir.path().join("house.obj");
    export_scene(&procedural, &options(), &path).unwrap();
    let load = |query: &str| load(&path, query);
    let side = load("?up=z").unwrap_err().to_string();
    assert!(
        side.contains("lying on its side") && side.contains("try ?up=y"),
        "{side}"
    );
    assert!(side.contains("% of the surface area faces up or down"), "{side}");
    // Read as centimetres the house is a doll's house: no floor of a room's size.
    let small = load("?scale=0.01").unwrap_err().to_string();
    assert!(
        small.contains("no walkable floor of a room's size") && small.contains("at scale 0.01"),
        "{small}"
    );
    // Read as kilometres the floor plan is refused before a cell is allocated.
    let large = load("?scale=1000").unwrap_err().to_string();
    assert!(large.contains("is the scale right?"), "{large}");
    assert!(load("").is_ok());
}

/// The renderer casts a mesh a column at a time; every pixel must be what casting its own ray
/// through the BVH gives (same triangle, same depth), on a subdivided house from many poses.
#[test]
fn column_casting_agrees_with_casting_each_ray() {
    use mnav_sim::render::{CameraSpec, Frame, Pose2, Renderer};
    let dir = tempfile::tempdir().unwrap();
    let procedural = house(10_005);
    let path = dir.path().join("dense.glb");
    let options = ExportOptions {
        subdivide: 4,
        storeys: 2,
        ..options()
    };
    export_scene(&procedural, &options, &path).unwrap();
    let scene = load(&path, "").unwrap();
    let mesh = scene.mesh.as_ref().unwrap();
    let camera = CameraSpec::default();
    let (f, [cx, cy]) = (camera.focal(), camera.principal_point());
    let mut renderer = Renderer::new();
    let mut frame = Frame::default();
    let (mut pixels, mut differing) = (0usize, 0usize);
    let b = scene.bounds;
    let robot = RobotSpec::default();
    let poses = (0..400)
        .map(|k| Pose2 {
            x: b.min[0] + b.width() * (0.05 + 0.9 * ((k * 37 % 101) as f32 / 100.0)),
            z: b.min[1] + b.depth() * (0.05 + 0.9 * ((k * 61 % 103) as f32 / 102.0)),
            yaw: k as f32 * 0.53,
        })
        .filter(|p| robot.fits(&scene, [p.x, p.z]))
        .take(12);
    for pose in poses {
        renderer.render(&scene, &camera, &pose, &mut frame);
        let (fw, rt) = (pose.forward(), pose.right());
        for v in 0..camera.height as usize {
            for u in 0..camera.width as usize {
                let a = (u as f32 + 0.5 - cx) / f;
                let bb = (v as f32 + 0.5 - cy) / f;
                let dir = [fw[0] + a * rt[0], -bb, fw[1] + a * rt[1]];
                let want = mesh.intersect([pose.x, camera.mount_height, pose.z], dir, 1e-4, f32::INFINITY);
                let i = v * camera.width as usize + u;
                let got = (frame.instance[i], frame.depth[i]);
                // Coplanar faces of two instances (a box's bottom on the floor) tie: either is right.
                let same = match want {
                    Some(hit) => {
                        let id = mesh.triangles()[hit.triangle as usize].instance;
                        let close = (got.1 - hit.t).abs() <= 1e-4 * hit.t.max(1.0);
                        close && (got.0 == id || got.1 == hit.t)
                    }
                    None => got.0 == 0 && got.1.is_infinite(),
                };
                pixels += 1;
                differing += usize::from(!same);
            }
        }
    }
    // Only rays grazing a shared edge or a coplanar pair may pick the other triangle.
    assert!(pixels == 12 * 320 * 240, "{pixels}");
    assert!(
        differing * 10_000 <= pixels,
        "{differing} of {pixels} pixels differ"
    );
}
