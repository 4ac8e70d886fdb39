//! Procedural multi-room houses from a seed.
//!
//! The floor is split recursively (binary space partition) into rooms; every split wall gets one
//! door, which keeps all rooms connected, and a few split walls get a second door, which makes loops
//! (two routes between some rooms, so Alt Goal and Shortcut episodes mean something). Doors avoid the
//! T-junctions of other walls. Furniture stands along the walls and, in larger rooms, in the middle;
//! a piece that would cut a room off (checked by a flood fill of the free floor for the robot) is
//! left out. Every box gets its own texture seed, so no two surfaces look alike.

use mnav_core::rng::SplitMix64;

use crate::scene::{CEILING_INSTANCE, Category, Door, Rect, Room, Scene, SceneBox};

/// How big a house to make.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HouseSize {
    /// About 8 × 10 m, 3–5 rooms.
    Small,
    /// About 14 × 16 m, 6–10 rooms (one floor of a family house).
    Medium,
    /// About 30 × 36 m, an office-sized floor for the paper's scale tests.
    Large,
}

impl HouseSize {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "small" => Some(HouseSize::Small),
            "medium" => Some(HouseSize::Medium),
            "large" => Some(HouseSize::Large),
            _ => None,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            HouseSize::Small => "small",
            HouseSize::Medium => "medium",
            HouseSize::Large => "large",
        }
    }

    fn extent(&self) -> [f32; 2] {
        match self {
            HouseSize::Small => [8.0, 10.0],
            HouseSize::Medium => [14.0, 16.0],
            HouseSize::Large => [30.0, 36.0],
        }
    }

    fn max_room_side(&self) -> f32 {
        match self {
            HouseSize::Small => 5.0,
            HouseSize::Medium => 5.5,
            HouseSize::Large => 7.0,
        }
    }
}

/// Geometry constants of generated houses (metres).
pub const WALL_THICKNESS: f32 = 0.12;
pub const CEILING_HEIGHT: f32 = 2.6;
pub const DOOR_WIDTH: f32 = 1.0;
pub const DOOR_HEIGHT: f32 = 2.05;
const MIN_ROOM_SIDE: f32 = 2.6;
/// Robot footprint used to keep furniture from cutting rooms off (the default robot, with margin).
const CLEARANCE_RADIUS: f32 = 0.25;
const CLEARANCE_HEIGHT: f32 = 0.5;

/// A wall between two regions, before doors are cut into it.
#[derive(Debug, Clone)]
struct SplitWall {
    /// 0: the wall runs along z at x = `at`; 1: along x at z = `at`.
    axis: usize,
    at: f32,
    from: f32,
    to: f32,
    doors: Vec<f32>,
}

/// Generates the house of a seed.
pub fn procedural_house(seed: u64, size: HouseSize) -> Scene {
    let mut rng = SplitMix64::new(seed ^ 0x4855_5345);
    let [w, d] = size.extent();
    let bounds = Rect::new(0.0, 0.0, w, d);
    let mut rooms = Vec::new();
    let mut walls = Vec::new();
    split(bounds, size.max_room_side(), &mut rng, &mut rooms, &mut walls);

    // One door per split wall, then extra doors for loops.
    for i in 0..walls.len() {
        if let Some(at) = door_position(&walls, i, &mut rng) {
            walls[i].doors.push(at);
        }
    }
    let extra = (walls.len() / 3).max(1);
    for _ in 0..extra {
        let i = rng.below(walls.len().max(1));
        if i < walls.len()
            && walls[i].to - walls[i].from > 3.0 * DOOR_WIDTH
            && let Some(at) = door_position(&walls, i, &mut rng)
        {
            walls[i].doors.push(at);
        }
    }

    let mut boxes = Vec::new();
    let mut next_instance = CEILING_INSTANCE + 1;
    let mut instance = || {
        let id = next_instance;
        next_instance += 1;
        id
    };
    let half = WALL_THICKNESS / 2.0;
    // Outer walls.
    for r in [
        Rect::new(-half, -half, w + half, half),
        Rect::new(-half, d - half, w + half, d + half),
        Rect::new(-half, -half, half, d + half),
        Rect::new(w - half, -half, w + half, d + half),
    ] {
        let id = instance();
        boxes.push(wall_box(r, 0.0, CEILING_HEIGHT, id, rng.next_u64() as u32));
    }
    let mut doors = Vec::new();
    for wall in &walls {
        let id = instance();
        let texture = rng.next_u64() as u32;
        let mut cuts: Vec<f32> = wall.doors.clone();
        cuts.sort_by(f32::total_cmp);
        let mut start = wall.from;
        for &c in &cuts {
            let (a, b) = (c - DOOR_WIDTH / 2.0, c + DOOR_WIDTH / 2.0);
            boxes.push(wall_box(
                wall_rect(wall, start, a),
                0.0,
                CEILING_HEIGHT,
                id,
                texture,
            ));
            // The lintel above the door.
            boxes.push(wall_box(
                wall_rect(wall, a, b),
                DOOR_HEIGHT,
                CEILING_HEIGHT,
                id,
                texture,
            ));
            let door_rect = wall_rect(wall, a, b);
            doors.push(Door {
                rect: door_rect,
                rooms: rooms_beside(&rooms, wall, c),
            });
            start = b;
        }
        boxes.push(wall_box(
            wall_rect(wall, start, wall.to),
            0.0,
            CEILING_HEIGHT,
            id,
            texture,
        ));
    }
    boxes.retain(|b| b.footprint.width() > 1e-3 && b.footprint.depth() > 1e-3);

    let mut scene = Scene {
        name: format!("procedural:{seed}:{}", size.name()),
        bounds: Rect::new(-half, -half, w + half, d + half),
        height: CEILING_HEIGHT,
        boxes,
        rooms: rooms
            .iter()
            .enumerate()
            .map(|(i, r)| Room {
                rect: *r,
                name: format!("room {i}"),
            })
            .collect(),
        doors,
        floor_texture: rng.next_u64() as u32,
        ceiling_texture: rng.next_u64() as u32,
        textures: crate::texture::TextureStyle::default(),
        mesh: None,
        collision: Vec::new(),
    };
    furnish(&mut scene, &mut rng, &mut instance);
    scene
}

fn wall_box(footprint: Rect, y0: f32, y1: f32, instance: u32, texture: u32) -> SceneBox {
    SceneBox {
        footprint,
        y0,
        y1,
        instance,
        category: Category::Wall,
        texture,
    }
}

fn wall_rect(wall: &SplitWall, from: f32, to: f32) -> Rect {
    let half = WALL_THICKNESS / 2.0;
    if wall.axis == 0 {
        Rect::new(wall.at - half, from, wall.at + half, to)
    } else {
        Rect::new(from, wall.at - half, to, wall.at + half)
    }
}

fn split(
    region: Rect,
    max_side: f32,
    rng: &mut SplitMix64,
    rooms: &mut Vec<Rect>,
    walls: &mut Vec<SplitWall>,
) {
    let (w, d) = (region.width(), region.depth());
    let long = w.max(d);
    // Big regions always split; mid-sized ones sometimes stay one large room.
    let must = long > max_side;
    let can = long >= 2.0 * MIN_ROOM_SIDE;
    if !can || (!must && rng.unit() < 0.5) {
        rooms.push(region);
        return;
    }
    let axis = if w >= d { 0 } else { 1 };
    let (lo, hi) = if axis == 0 {
        (region.min[0], region.max[0])
    } else {
        (region.min[1], region.max[1])
    };
    let t = 0.35 + 0.3 * rng.unit();
    let at = (lo + t * (hi - lo)).clamp(lo + MIN_ROOM_SIDE, hi - MIN_ROOM_SIDE);
    let (a, b) = if axis == 0 {
        (
            Rect::new(region.min[0], region.min[1], at, region.max[1]),
            Rect::new(at, region.min[1], region.max[0], region.max[1]),
        )
    } else {
        (
            Rect::new(region.min[0], region.min[1], region.max[0], at),
            Rect::new(region.min[0], at, region.max[0], region.max[1]),
        )
    };
    let (from, to) = if axis == 0 {
        (region.min[1], region.max[1])
    } else {
        (region.min[0], region.max[0])
    };
    walls.push(SplitWall {
        axis,
        at,
        from,
        to,
        doors: Vec::new(),
    });
    split(a, max_side, rng, rooms, walls);
    split(b, max_side, rng, rooms, walls);
}

/// A door centre on wall `i` away from its ends, from other walls meeting it, and from its doors.
fn door_position(walls: &[SplitWall], i: usize, rng: &mut SplitMix64) -> Option<f32> {
    let wall = &walls[i];
    let margin = DOOR_WIDTH / 2.0 + 0.3;
    // Positions along this wall where a perpendicular wall touches it.
    let mut blocked: Vec<f32> = walls
        .iter()
        .filter(|o| o.axis != wall.axis)
        .filter(|o| (o.from - wall.at).abs() < 1e-3 || (o.to - wall.at).abs() < 1e-3)
        .filter(|o| o.at > wall.from - 1e-3 && o.at < wall.to + 1e-3)
        .map(|o| o.at)
        .collect();
    blocked.extend(wall.doors.iter().copied());
    if wall.to - wall.from < 2.0 * margin {
        return None;
    }
    // Well clear of junctions first; then merely clear of them (a wall's only door must exist).
    for clearance in [DOOR_WIDTH + 0.3, DOOR_WIDTH / 2.0 + WALL_THICKNESS] {
        for _ in 0..32 {
            let c = wall.from + margin + rng.unit() * (wall.to - wall.from - 2.0 * margin);
            if blocked.iter().all(|b| (b - c).abs() > clearance) {
                return Some(c);
            }
        }
    }
    None
}

fn rooms_beside(rooms: &[Rect], wall: &SplitWall, c: f32) -> [usize; 2] {
    let probe = |offset: f32| {
        let p = if wall.axis == 0 {
            [wall.at + offset, c]
        } else {
            [c, wall.at + offset]
        };
        rooms.iter().position(|r| r.contains(p)).unwrap_or(usize::MAX)
    };
    [probe(-0.2), probe(0.2)]
}

/// Places furniture room by room, keeping every door reachable from every other.
fn furnish(scene: &mut Scene, rng: &mut SplitMix64, instance: &mut impl FnMut() -> u32) {
    let rooms: Vec<Rect> = scene.rooms.iter().map(|r| r.rect).collect();
    for (room_index, room) in rooms.iter().enumerate() {
        let inner = room.inflated(-WALL_THICKNESS / 2.0 - 0.02);
        let area = inner.width() * inner.depth();
        let pieces = 1 + rng.below(((area / 6.0) as usize).clamp(1, 5));
        let mut has_bed = false;
        let mut placed = 0;
        for _ in 0..pieces * 6 {
            if placed == pieces {
                break;
            }
            let (category, wr, dr, hr) = Category::FURNITURE[rng.below(Category::FURNITURE.len())];
            let (mut fw, mut fd) = (lerp(wr, rng.unit()), lerp(dr, rng.unit()));
            let height = lerp(hr, rng.unit());
            // Against a random wall (depth along the wall's normal) or free-standing for tables.
            let side = rng.below(if category == Category::Table { 5 } else { 4 });
            if side == 1 || side == 3 {
                std::mem::swap(&mut fw, &mut fd);
            }
            if fw > inner.width() - 1.2 || fd > inner.depth() - 1.2 {
                continue;
            }
            let along = |span: f32, len: f32, rng: &mut SplitMix64| rng.unit() * (span - len).max(0.0);
            let (x0, z0) = match side {
                0 => (inner.min[0] + along(inner.width(), fw, rng), inner.min[1]),
                1 => (inner.max[0] - fw, inner.min[1] + along(inner.depth(), fd, rng)),
                2 => (inner.min[0] + along(inner.width(), fw, rng), inner.max[1] - fd),
                3 => (inner.min[0], inner.min[1] + along(inner.depth(), fd, rng)),
                _ => (inner.centre()[0] - fw / 2.0, inner.centre()[1] - fd / 2.0),
            };
            let footprint = Rect::new(x0, z0, x0 + fw, z0 + fd);
            let near_door = scene
                .doors
                .iter()
                .any(|d| rects_overlap(&d.rect.inflated(0.9), &footprint));
            let overlaps = scene
                .boxes
                .iter()
                .filter(|b| b.category != Category::Wall)
                .any(|b| rects_overlap(&b.footprint.inflated(0.1), &footprint));
            if near_door || overlaps {
                continue;
            }
            let piece = SceneBox {
                footprint,
                y0: 0.0,
                y1: height,
                instance: 0,
                category,
                texture: rng.next_u64() as u32,
            };
            scene.boxes.push(piece);
            if doors_connected(scene) {
                let id = instance();
                if let Some(last) = scene.boxes.last_mut() {
                    last.instance = id;
                }
                has_bed |= category == Category::Bed;
                placed += 1;
            } else {
                scene.boxes.pop();
            }
        }
        let name = if has_bed { "bedroom" } else { "room" };
        scene.rooms[room_index].name = format!("{name} {room_index}");
    }
}

fn lerp(range: [f32; 2], t: f32) -> f32 {
    range[0] + (range[1] - range[0]) * t
}

fn rects_overlap(a: &Rect, b: &Rect) -> bool {
    a.min[0] < b.max[0] && b.min[0] < a.max[0] && a.min[1] < b.max[1] && b.min[1] < a.max[1]
}

/// Whether every door centre can reach every other for the clearance robot (flood fill on a grid).
pub(crate) fn doors_connected(scene: &Scene) -> bool {
    let grid = FreeGrid::new(scene, CLEARANCE_RADIUS, CLEARANCE_HEIGHT, 0.1);
    let mut cells = scene.doors.iter().filter_map(|d| grid.cell_of(d.rect.centre()));
    let Some(first) = cells.next() else {
        return true;
    };
    let reached = grid.flood(first);
    scene
        .doors
        .iter()
        .filter_map(|d| grid.cell_of(d.rect.centre()))
        .all(|c| reached[c])
}

/// The free floor for a disc robot, sampled on a square grid.
#[derive(Debug, Clone)]
pub struct FreeGrid {
    pub origin: [f32; 2],
    pub cell: f32,
    pub nx: usize,
    pub nz: usize,
    pub free: Vec<bool>,
}

impl FreeGrid {
    pub fn new(scene: &Scene, radius: f32, robot_height: f32, cell: f32) -> Self {
        let origin = scene.bounds.min;
        let nx = (scene.bounds.width() / cell).ceil() as usize + 1;
        let nz = (scene.bounds.depth() / cell).ceil() as usize + 1;
        let mut free = vec![true; nx * nz];
        let inner = scene.bounds.inflated(-radius);
        for iz in 0..nz {
            for ix in 0..nx {
                let p = [origin[0] + ix as f32 * cell, origin[1] + iz as f32 * cell];
                free[iz * nx + ix] = inner.contains(p);
            }
        }
        for b in scene.obstacles(robot_height) {
            let r = b.footprint.inflated(radius);
            let ix0 = ((r.min[0] - origin[0]) / cell).floor().max(0.0) as usize;
            let iz0 = ((r.min[1] - origin[1]) / cell).floor().max(0.0) as usize;
            let ix1 = (((r.max[0] - origin[0]) / cell).ceil() as usize).min(nx - 1);
            let iz1 = (((r.max[1] - origin[1]) / cell).ceil() as usize).min(nz - 1);
            for iz in iz0..=iz1 {
                for ix in ix0..=ix1 {
                    let p = [origin[0] + ix as f32 * cell, origin[1] + iz as f32 * cell];
                    if b.footprint.distance_to(p) < radius {
                        free[iz * nx + ix] = false;
                    }
                }
            }
        }
        Self {
            origin,
            cell,
            nx,
            nz,
            free,
        }
    }

    pub fn cell_of(&self, p: [f32; 2]) -> Option<usize> {
        let ix = ((p[0] - self.origin[0]) / self.cell).round();
        let iz = ((p[1] - self.origin[1]) / self.cell).round();
        if ix < 0.0 || iz < 0.0 || ix as usize >= self.nx || iz as usize >= self.nz {
            return None;
        }
        let c = iz as usize * self.nx + ix as usize;
        self.free[c].then_some(c)
    }

    pub fn centre_of(&self, c: usize) -> [f32; 2] {
        [
            self.origin[0] + (c % self.nx) as f32 * self.cell,
            self.origin[1] + (c / self.nx) as f32 * self.cell,
        ]
    }

    /// Cells reachable from `start` through 4-connected free cells.
    pub fn flood(&self, start: usize) -> Vec<bool> {
        let mut seen = vec![false; self.free.len()];
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(c) = stack.pop() {
            let (x, z) = (c % self.nx, c / self.nx);
            let mut visit = |n: usize| {
                if self.free[n] && !seen[n] {
                    seen[n] = true;
                    stack.push(n);
                }
            };
            if x > 0 {
                visit(c - 1);
            }
            if x + 1 < self.nx {
                visit(c + 1);
            }
            if z > 0 {
                visit(c - self.nx);
            }
            if z + 1 < self.nz {
                visit(c + self.nx);
            }
        }
        seen
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn houses_are_deterministic_connected_and_looped() {
        for size in [HouseSize::Small, HouseSize::Medium, HouseSize::Large] {
            for seed in 0..6 {
                let a = procedural_house(seed, size);
                assert_eq!(a, procedural_house(seed, size), "seed {seed} not deterministic");
                assert!(
                    a.rooms.len() >= 2,
                    "{size:?} seed {seed}: {} rooms",
                    a.rooms.len()
                );
                assert!(doors_connected(&a), "{size:?} seed {seed}: rooms cut off");
                for (i, _) in a.rooms.iter().enumerate() {
                    assert!(
                        a.doors.iter().any(|d| d.rooms.contains(&i)),
                        "{size:?} seed {seed}: room {i} has no door"
                    );
                }
                // Rooms + loops: more doors than a tree of rooms needs, so two routes exist somewhere.
                assert!(
                    a.doors.len() >= a.rooms.len(),
                    "{size:?} seed {seed}: no loop ({} doors, {} rooms)",
                    a.doors.len(),
                    a.rooms.len()
                );
                let furniture = a.objects().count();
                assert!(
                    furniture >= a.rooms.len() / 2,
                    "{size:?} seed {seed}: only {furniture} objects"
                );
                // Instance ids are unique per object and never the floor's or ceiling's.
                let mut ids: Vec<u32> = a.objects().map(|b| b.instance).collect();
                ids.sort_unstable();
                let n = ids.len();
                ids.dedup();
                assert_eq!(ids.len(), n);
                assert!(ids.iter().all(|&i| i > CEILING_INSTANCE));
            }
        }
        assert_ne!(
            procedural_house(1, HouseSize::Small),
            procedural_house(2, HouseSize::Small)
        );
    }
}
