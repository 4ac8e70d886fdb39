//! What a scene is made of: axis-aligned boxes on a floor plane, with instance ids and categories.
//!
//! World frame: x east, z north, y up, metres; the floor is y = 0 and the ceiling y = `height`.
//! Walls, door frames and furniture are all [`SceneBox`]es, which keeps rendering, collision and
//! geodesics exact and fast.

use nalgebra::RealField;
use serde::{Deserialize, Serialize};

/// An axis-aligned rectangle on the floor plane (x, z): scenes use `f32`, the geodesic planner
/// `f64` (it works in double precision).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rect<T = f32> {
    pub min: [T; 2],
    pub max: [T; 2],
}

impl<T: Copy> Rect<T> {
    pub const fn new(x0: T, z0: T, x1: T, z1: T) -> Self {
        Self {
            min: [x0, z0],
            max: [x1, z1],
        }
    }
}

impl<T: RealField + Copy> Rect<T> {
    pub fn width(&self) -> T {
        self.max[0] - self.min[0]
    }

    pub fn depth(&self) -> T {
        self.max[1] - self.min[1]
    }

    pub fn centre(&self) -> [T; 2] {
        let half = nalgebra::convert::<f64, T>(0.5);
        [
            half * (self.min[0] + self.max[0]),
            half * (self.min[1] + self.max[1]),
        ]
    }

    pub fn contains(&self, p: [T; 2]) -> bool {
        p[0] >= self.min[0] && p[0] <= self.max[0] && p[1] >= self.min[1] && p[1] <= self.max[1]
    }

    /// The rectangle grown by `d` on every side (shrunk for a negative `d`).
    pub fn inflated(&self, d: T) -> Self {
        Self::new(self.min[0] - d, self.min[1] - d, self.max[0] + d, self.max[1] + d)
    }

    /// Whether `min <= max` fails on an axis (a rectangle shrunk past nothing).
    pub fn is_empty(&self) -> bool {
        !(self.min[0] <= self.max[0] && self.min[1] <= self.max[1])
    }

    /// Whether the two closed rectangles share a point.
    pub fn overlaps(&self, o: &Self) -> bool {
        self.min[0] <= o.max[0]
            && o.min[0] <= self.max[0]
            && self.min[1] <= o.max[1]
            && o.min[1] <= self.max[1]
    }

    /// Squared distance from a point to the rectangle (0 inside).
    pub fn distance_squared_to(&self, p: [T; 2]) -> T {
        let zero = T::zero();
        let dx = (self.min[0] - p[0]).max(zero).max(p[0] - self.max[0]);
        let dz = (self.min[1] - p[1]).max(zero).max(p[1] - self.max[1]);
        dx * dx + dz * dz
    }

    /// Distance from a point to the rectangle (0 inside).
    pub fn distance_to(&self, p: [T; 2]) -> T {
        self.distance_squared_to(p).sqrt()
    }

    /// The corners, counter-clockwise from `min` (x then z).
    pub fn corners(&self) -> [[T; 2]; 4] {
        [
            self.min,
            [self.max[0], self.min[1]],
            self.max,
            [self.min[0], self.max[1]],
        ]
    }
}

impl Rect<f32> {
    /// The same rectangle in double precision.
    pub fn to_f64(&self) -> Rect<f64> {
        Rect::new(
            f64::from(self.min[0]),
            f64::from(self.min[1]),
            f64::from(self.max[0]),
            f64::from(self.max[1]),
        )
    }
}

/// What an object is, for goal picking and segmentation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Category {
    Wall,
    Floor,
    Ceiling,
    Bed,
    Sofa,
    Table,
    Chair,
    Cabinet,
    Shelf,
    Plant,
    Television,
    Counter,
    Bin,
    Other,
}

impl Category {
    /// Furniture categories a procedural house draws from, with footprint and height ranges (metres).
    pub const FURNITURE: [FurnitureSpec; 10] = [
        (Category::Bed, [1.4, 2.0], [1.9, 2.1], [0.45, 0.6]),
        (Category::Sofa, [1.6, 2.2], [0.8, 0.95], [0.7, 0.9]),
        (Category::Table, [0.8, 1.6], [0.8, 1.0], [0.72, 0.78]),
        (Category::Chair, [0.45, 0.55], [0.45, 0.55], [0.8, 1.0]),
        (Category::Cabinet, [0.6, 1.2], [0.4, 0.6], [0.8, 1.9]),
        (Category::Shelf, [0.8, 1.4], [0.3, 0.4], [1.6, 2.0]),
        (Category::Plant, [0.35, 0.5], [0.35, 0.5], [0.6, 1.4]),
        (Category::Television, [0.9, 1.4], [0.35, 0.45], [1.0, 1.3]),
        (Category::Counter, [1.2, 2.4], [0.55, 0.65], [0.88, 0.92]),
        (Category::Bin, [0.3, 0.4], [0.3, 0.4], [0.4, 0.6]),
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Category::Wall => "wall",
            Category::Floor => "floor",
            Category::Ceiling => "ceiling",
            Category::Bed => "bed",
            Category::Sofa => "sofa",
            Category::Table => "table",
            Category::Chair => "chair",
            Category::Cabinet => "cabinet",
            Category::Shelf => "shelf",
            Category::Plant => "plant",
            Category::Television => "television",
            Category::Counter => "counter",
            Category::Bin => "bin",
            Category::Other => "other",
        }
    }
}

/// A furniture category with its width, depth and height ranges (metres).
pub type FurnitureSpec = (Category, [f32; 2], [f32; 2], [f32; 2]);

/// A solid axis-aligned box: its floor footprint and vertical extent.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneBox {
    pub footprint: Rect,
    pub y0: f32,
    pub y1: f32,
    /// Instance id shown in the segmentation image (unique per object; walls share one per wall).
    pub instance: u32,
    pub category: Category,
    /// Seed of the box's procedural texture.
    pub texture: u32,
}

/// A room of a house (for naming goals and for the floor plan).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Room {
    pub rect: Rect,
    pub name: String,
}

/// A door: the gap in a wall between two rooms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Door {
    pub rect: Rect,
    pub rooms: [usize; 2],
}

/// Instance ids of the floor and the ceiling; 0 means "no surface" (outside the scene).
pub const FLOOR_INSTANCE: u32 = 1;
pub const CEILING_INSTANCE: u32 = 2;

/// A whole scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub name: String,
    /// Everything lies inside these bounds (the outer walls included).
    pub bounds: Rect,
    pub height: f32,
    pub boxes: Vec<SceneBox>,
    pub rooms: Vec<Room>,
    pub doors: Vec<Door>,
    pub floor_texture: u32,
    pub ceiling_texture: u32,
    /// How the procedural surfaces are textured (mesh scenes keep their own materials).
    #[serde(default)]
    pub textures: crate::texture::TextureStyle,
    /// Triangles of an imported mesh scene ([`crate::mesh`]); `None` for procedural scenes. When set,
    /// the renderer draws these instead of `boxes` and the floor and ceiling planes. Not serialised.
    #[serde(skip)]
    pub mesh: Option<std::sync::Arc<crate::mesh::MeshGeometry>>,
    /// Invisible boxes that stand in for the mesh in collisions and geodesics (never drawn).
    #[serde(default)]
    pub collision: Vec<SceneBox>,
}

impl Scene {
    /// The scene with its procedural surfaces in `style`; a smooth scene's name says so, so that
    /// the name parses back to the same scene.
    pub fn with_textures(mut self, style: crate::texture::TextureStyle) -> Self {
        self.textures = style;
        if style != crate::texture::TextureStyle::default() && self.mesh.is_none() {
            self.name = format!("{}?textures={}", self.name, style.name());
        }
        self
    }

    /// The floor's height under a floor-plan point: 0 but where a mesh scene's level is not flat.
    pub fn floor_height(&self, p: [f32; 2]) -> f32 {
        crate::render::floor_height(self.mesh.as_deref(), p)
    }

    /// The height of the optical centre of `camera` at `pose`: its mount height above the local floor.
    pub fn eye_height(&self, pose: &crate::render::Pose2, camera: &crate::render::CameraSpec) -> f32 {
        crate::render::eye_height(self.mesh.as_deref(), pose, camera)
    }

    /// Boxes a robot of height `robot_height` can collide with (everything that reaches below it),
    /// the invisible collision proxies of a mesh scene included.
    pub fn obstacles(&self, robot_height: f32) -> impl Iterator<Item = &SceneBox> {
        self.boxes
            .iter()
            .chain(&self.collision)
            .filter(move |b| b.y0 < robot_height && b.y1 > 0.0)
    }

    /// Footprints of those obstacles.
    pub fn obstacle_footprints(&self, robot_height: f32) -> Vec<Rect> {
        self.obstacles(robot_height).map(|b| b.footprint).collect()
    }

    /// Objects (not walls, floor or ceiling), one entry per instance.
    pub fn objects(&self) -> impl Iterator<Item = &SceneBox> {
        self.boxes.iter().filter(|b| b.category != Category::Wall)
    }

    /// Every object a goal can be (boxes and mesh instances that are not wall, floor or ceiling):
    /// instance id and floor footprint.
    pub fn goal_objects(&self) -> Vec<(u32, Rect)> {
        let structural = |c: Category| matches!(c, Category::Wall | Category::Floor | Category::Ceiling);
        let mut out: Vec<(u32, Rect)> = self
            .boxes
            .iter()
            .filter(|b| !structural(b.category))
            .map(|b| (b.instance, b.footprint))
            .collect();
        if let Some(mesh) = &self.mesh {
            out.extend(
                mesh.instances()
                    .iter()
                    .filter(|i| !structural(i.category) && i.stands_on_floor())
                    .map(|i| (i.id, Rect::new(i.min[0], i.min[2], i.max[0], i.max[2]))),
            );
        }
        out
    }

    /// Whether a disc of `radius` at `p` overlaps no obstacle and stays inside the bounds.
    pub fn is_free(&self, p: [f32; 2], radius: f32, robot_height: f32) -> bool {
        self.bounds.inflated(-radius).contains(p)
            && self
                .obstacles(robot_height)
                .all(|b| b.footprint.distance_to(p) >= radius)
    }
}
