//! Top-down floor plans: walls, furniture, routes and markers, as an RGB image (x right, z down).
//! A mesh scene's plan is its level's walkable region (light), what blocks it (grey) and its
//! objects (outlined).

use crate::scene::{Category, Scene};

/// An RGB image, 3 bytes per pixel, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// Draws a floor plan at `pixels_per_metre`.
#[derive(Debug, Clone)]
pub struct FloorPlan {
    origin: [f32; 2],
    scale: f32,
    pub image: Image,
}

pub const TEACH_BLUE: [u8; 3] = [40, 90, 220];
pub const DRIVEN_RED: [u8; 3] = [220, 40, 40];
pub const GOAL_GREEN: [u8; 3] = [20, 170, 60];
pub const START_ORANGE: [u8; 3] = [240, 140, 20];
pub const OBJECT_PURPLE: [u8; 3] = [150, 60, 170];

impl FloorPlan {
    pub fn new(scene: &Scene, pixels_per_metre: f32) -> Self {
        let margin = 0.3;
        let origin = [scene.bounds.min[0] - margin, scene.bounds.min[1] - margin];
        let width = ((scene.bounds.width() + 2.0 * margin) * pixels_per_metre)
            .ceil()
            .max(1.0) as u32;
        let height = ((scene.bounds.depth() + 2.0 * margin) * pixels_per_metre)
            .ceil()
            .max(1.0) as u32;
        let image = Image {
            width,
            height,
            rgb: vec![255; width as usize * height as usize * 3],
        };
        let mut plan = Self {
            origin,
            scale: pixels_per_metre,
            image,
        };
        plan.fill_rect(scene.bounds.min, scene.bounds.max, [236, 232, 224]);
        // Furniture first, walls on top; lintels (above head height) are not drawn.
        // A mesh scene's collision proxies stand for all of its obstacles, walls included.
        for b in scene
            .boxes
            .iter()
            .chain(&scene.collision)
            .filter(|b| b.category != Category::Wall)
        {
            plan.fill_rect(b.footprint.min, b.footprint.max, [160, 160, 170]);
        }
        for b in scene
            .boxes
            .iter()
            .filter(|b| b.category == Category::Wall && b.y0 <= 0.0)
        {
            plan.fill_rect(b.footprint.min, b.footprint.max, [50, 50, 55]);
        }
        // A mesh scene's objects on its level, outlined over the obstacles they make.
        if scene.mesh.is_some() {
            for (_, r) in scene.goal_objects() {
                plan.outline(r.min, r.max, OBJECT_PURPLE);
            }
        }
        plan
    }

    /// A rectangle's outline, one pixel wide.
    pub fn outline(&mut self, min: [f32; 2], max: [f32; 2], colour: [u8; 3]) {
        let corners = [min, [max[0], min[1]], max, [min[0], max[1]], min];
        self.polyline(&corners, colour, 1);
    }

    /// The floor-plan point `[x, z]` at the image's top-left corner.
    pub fn origin(&self) -> [f32; 2] {
        self.origin
    }

    pub fn pixels_per_metre(&self) -> f32 {
        self.scale
    }

    fn to_pixel(&self, p: [f32; 2]) -> [f32; 2] {
        [
            (p[0] - self.origin[0]) * self.scale,
            (p[1] - self.origin[1]) * self.scale,
        ]
    }

    fn put(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.image.width && (y as u32) < self.image.height {
            let i = (y as usize * self.image.width as usize + x as usize) * 3;
            self.image.rgb[i..i + 3].copy_from_slice(&colour);
        }
    }

    pub fn fill_rect(&mut self, min: [f32; 2], max: [f32; 2], colour: [u8; 3]) {
        let (a, b) = (self.to_pixel(min), self.to_pixel(max));
        for y in a[1].floor() as i64..=b[1].ceil() as i64 - 1 {
            for x in a[0].floor() as i64..=b[0].ceil() as i64 - 1 {
                self.put(x, y, colour);
            }
        }
    }

    /// A polyline, `thickness` pixels wide.
    pub fn polyline(&mut self, points: &[[f32; 2]], colour: [u8; 3], thickness: i64) {
        for w in points.windows(2) {
            let (a, b) = (self.to_pixel(w[0]), self.to_pixel(w[1]));
            let steps = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).max(1);
            for k in 0..=steps {
                let t = k as f32 / steps as f32;
                let (x, y) = (
                    (a[0] + (b[0] - a[0]) * t) as i64,
                    (a[1] + (b[1] - a[1]) * t) as i64,
                );
                for dy in -(thickness / 2)..=(thickness - 1) / 2 {
                    for dx in -(thickness / 2)..=(thickness - 1) / 2 {
                        self.put(x + dx, y + dy, colour);
                    }
                }
            }
        }
    }

    /// A filled disc of `radius` metres.
    pub fn disc(&mut self, centre: [f32; 2], radius: f32, colour: [u8; 3]) {
        let c = self.to_pixel(centre);
        let r = (radius * self.scale).max(1.5);
        for y in (c[1] - r).floor() as i64..=(c[1] + r).ceil() as i64 {
            for x in (c[0] - r).floor() as i64..=(c[0] + r).ceil() as i64 {
                let (dx, dy) = (x as f32 + 0.5 - c[0], y as f32 + 0.5 - c[1]);
                if dx * dx + dy * dy <= r * r {
                    self.put(x, y, colour);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::{HouseSize, procedural_house};

    #[test]
    fn plans_show_walls_routes_and_markers() {
        let scene = procedural_house(2, HouseSize::Small);
        let mut plan = FloorPlan::new(&scene, 20.0);
        let (w, h) = (plan.image.width, plan.image.height);
        assert_eq!(w, ((scene.bounds.width() + 0.6) * 20.0).ceil() as u32);
        let at = |plan: &FloorPlan, p: [f32; 2]| {
            let q = plan.to_pixel(p);
            let i = (q[1] as usize * plan.image.width as usize + q[0] as usize) * 3;
            [plan.image.rgb[i], plan.image.rgb[i + 1], plan.image.rgb[i + 2]]
        };
        // An outer wall is dark.
        assert_eq!(at(&plan, [scene.bounds.min[0] + 0.02, 2.0]), [50, 50, 55]);
        plan.polyline(&[[1.0, 1.0], [3.0, 1.0]], TEACH_BLUE, 3);
        plan.disc([2.0, 3.0], 0.2, GOAL_GREEN);
        assert_eq!(at(&plan, [2.0, 1.0]), TEACH_BLUE);
        assert_eq!(at(&plan, [2.0, 3.0]), GOAL_GREEN);
        assert_eq!(plan.image.rgb.len(), (w * h * 3) as usize);
    }
}
