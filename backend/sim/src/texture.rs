//! Procedural surface textures: pure functions of a surface's seed, what the surface is and the
//! world position on it (metres), so the same point looks the same from every view and no two
//! surfaces share a pattern.
//!
//! Two styles ([`TextureStyle`]). `interior` (the default) draws what rooms show an image matcher:
//! wooden planks and tiles with their joints on floors, painted walls with skirting boards and
//! framed prints, ceiling lamps, wood grain, woven fabric and panelled fronts on furniture — edges
//! and fine detail at a few centimetres. `smooth` is the earlier look: two colours mixed by smooth
//! noise with a 2 cm grain, kind to a matcher that reads geometry rather than pixels.
//!
//! The GPU renderer (`mnav_gpu`, `render.wgsl`) evaluates the same formulas in the same order.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::scene::Category;

mod lanes;
pub use lanes::LANES;

/// How a scene's surfaces are textured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TextureStyle {
    /// Structured detail like real interiors.
    #[default]
    Interior,
    /// Smooth colour blobs with a fine grain.
    Smooth,
}

impl TextureStyle {
    pub fn name(self) -> &'static str {
        match self {
            TextureStyle::Interior => "interior",
            TextureStyle::Smooth => "smooth",
        }
    }
}

impl FromStr for TextureStyle {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "interior" => Ok(TextureStyle::Interior),
            "smooth" => Ok(TextureStyle::Smooth),
            other => Err(format!("unknown texture style {other:?} (interior or smooth)")),
        }
    }
}

/// What a textured surface is, which decides its pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Look {
    /// The `smooth` style, whatever the surface.
    Smooth,
    Floor,
    Ceiling,
    Wall,
    Furniture,
}

impl Look {
    /// The look of a box of `category`.
    pub fn of(style: TextureStyle, category: Category) -> Self {
        match (style, category) {
            (TextureStyle::Smooth, _) => Look::Smooth,
            (TextureStyle::Interior, Category::Wall) => Look::Wall,
            (TextureStyle::Interior, Category::Floor) => Look::Floor,
            (TextureStyle::Interior, Category::Ceiling) => Look::Ceiling,
            (TextureStyle::Interior, _) => Look::Furniture,
        }
    }
}

/// 32-bit integer hash (lowbias32).
#[inline]
pub(crate) fn hash(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// A value in [0, 1) per lattice cell.
#[inline]
fn lattice(seed: u32, i: i32, j: i32) -> f32 {
    let h = hash(seed ^ (i as u32).wrapping_mul(0x9e37_79b9) ^ (j as u32).wrapping_mul(0x85eb_ca6b));
    // Through `i32` (24 bits: exact either way), which converts in one vector instruction.
    ((h >> 8) as i32) as f32 / (1u32 << 24) as f32
}

/// `floor` without a libm call (the default x86-64 target has no SSE4.1 `roundss`).
#[inline]
fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    t - i32::from(x < t as f32)
}

#[inline]
fn fract(x: f32) -> f32 {
    x - floor_i32(x) as f32
}

/// Smooth value noise in [0, 1].
#[inline]
fn value_noise(seed: u32, x: f32, y: f32) -> f32 {
    let (i, j) = (floor_i32(x), floor_i32(y));
    let (fx, fy) = (x - i as f32, y - j as f32);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let a = lattice(seed, i, j);
    let b = lattice(seed, i + 1, j);
    let c = lattice(seed, i, j + 1);
    let d = lattice(seed, i + 1, j + 1);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

type Rgb = [f32; 3];

#[inline]
fn colour_of(v: u32) -> Rgb {
    [
        (v & 0xff) as f32,
        ((v >> 8) & 0xff) as f32,
        ((v >> 16) & 0xff) as f32,
    ]
}

#[inline]
fn mix(a: Rgb, b: Rgb, k: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * k,
        a[1] + (b[1] - a[1]) * k,
        a[2] + (b[2] - a[2]) * k,
    ]
}

#[inline]
fn scale(a: Rgb, k: f32) -> Rgb {
    [a[0] * k, a[1] * k, a[2] * k]
}

#[inline]
fn grey(v: f32) -> Rgb {
    [v, v, v]
}

const WOOD_LIGHT: Rgb = [196.0, 150.0, 98.0];
const WOOD_DARK: Rgb = [104.0, 66.0, 38.0];
const GROUT: Rgb = [188.0, 186.0, 180.0];
const FRAME: Rgb = [42.0, 36.0, 30.0];
const LAMP: Rgb = [252.0, 248.0, 230.0];

/// A surface's texture: its seed's colours and parameters, computed once per surface.
#[derive(Debug, Clone, Copy)]
pub struct Texture {
    seed: u32,
    look: Look,
    hashed: u32,
    c0: Rgb,
    c1: Rgb,
    scale: f32,
    /// The look's base colour, which depends on the seed only (planks' wood, tiles' glaze, paint,
    /// furniture's wood or cloth): computed here rather than per pixel, by the same expression.
    base: Rgb,
}

impl Texture {
    pub fn new(seed: u32, look: Look) -> Self {
        let hashed = hash(seed.wrapping_add(0x51ed_270b));
        let (c0, c1) = (colour_of(hash(hashed ^ 1)), colour_of(hash(hashed ^ 2)));
        let h = hashed;
        let base = match look {
            Look::Smooth => c0,
            Look::Floor if h & 1 == 0 => {
                mix(mix(WOOD_DARK, WOOD_LIGHT, 0.3 + 0.5 * lattice(h, 0, 0)), c0, 0.15)
            }
            Look::Floor => mix(mix(c0, c1, 0.5), grey(200.0), 0.4),
            Look::Ceiling => mix(c0, grey(240.0), 0.75),
            Look::Wall => mix(c0, grey(235.0), 0.55),
            Look::Furniture => match h % 3 {
                0 => mix(mix(WOOD_DARK, WOOD_LIGHT, lattice(h, 1, 0)), c0, 0.2),
                1 => mix(c0, grey(128.0), 0.3),
                _ => c0,
            },
        };
        Self {
            seed,
            look,
            hashed,
            c0,
            c1,
            scale: 1.5 + (hashed >> 24) as f32 / 64.0,
            base,
        }
    }

    pub fn seed(&self) -> u32 {
        self.seed
    }

    pub fn look(&self) -> Look {
        self.look
    }

    /// The colour at `uv` (metres: `[along, height]` on a vertical face, `[x, z]` on a
    /// horizontal one).
    pub fn rgb(&self, uv: [f32; 2], vertical: bool) -> [u8; 3] {
        let c = match self.look {
            Look::Smooth => self.smooth(uv),
            Look::Floor => self.floor(uv),
            Look::Ceiling => self.ceiling(uv),
            Look::Wall => self.wall(uv, vertical),
            Look::Furniture => self.furniture(uv, vertical),
        };
        let byte = |v: f32| v.clamp(0.0, 255.0) as u8;
        [byte(c[0]), byte(c[1]), byte(c[2])]
    }

    /// Two colours mixed by smooth noise, fine grain on a 2 cm lattice, and for some seeds stripes
    /// or tiles.
    fn smooth(&self, uv: [f32; 2]) -> Rgb {
        let h = self.hashed;
        let mut t = value_noise(h, uv[0] * self.scale, uv[1] * self.scale);
        let grain = lattice(h ^ 0xabcd, floor_i32(uv[0] * 50.0), floor_i32(uv[1] * 50.0));
        match h % 3 {
            1 => {
                let s = (uv[0] + uv[1] * 0.3) * (4.0 + (h % 7) as f32);
                let stripes = s - floor_i32(s) as f32;
                t = 0.7 * t + 0.3 * f32::from(stripes > 0.5);
            }
            2 => {
                let tile = (floor_i32(uv[0] * 3.0) + floor_i32(uv[1] * 3.0)) & 1;
                t = 0.75 * t + 0.25 * tile as f32;
            }
            _ => {}
        }
        let k = (t * 0.85 + grain * 0.15).clamp(0.0, 1.0);
        mix(self.c0, self.c1, k)
    }

    /// Wooden planks in staggered rows with dark joints, or square tiles with grout lines.
    fn floor(&self, uv: [f32; 2]) -> Rgb {
        let h = self.hashed;
        let (u, v) = (uv[0], uv[1]);
        let fine = lattice(h ^ 0xabcd, floor_i32(u * 100.0), floor_i32(v * 25.0));
        if h & 1 == 0 {
            let width = 0.14 + ((h >> 4) & 7) as f32 * 0.01;
            let length = 1.0 + ((h >> 7) & 3) as f32 * 0.3;
            let i = floor_i32(u / width);
            let across = u / width - i as f32;
            let shifted = (v + lattice(h ^ 3, i, 0) * length) / length;
            let j = floor_i32(shifted);
            let along = (shifted - j as f32) * length;
            let tone = lattice(h ^ 5, i, j);
            let streaks = value_noise(h ^ 0x1234, u * 40.0, v * 2.0);
            let t = 0.35 * tone + 0.45 * streaks + 0.2 * fine;
            let wood = self.base;
            let c = mix(scale(wood, 0.7), wood, t);
            if across < 0.03 || along < 0.004 {
                scale(c, 0.45)
            } else {
                c
            }
        } else {
            let size = 0.3 + ((h >> 4) & 3) as f32 * 0.1;
            let (iu, iv) = (floor_i32(u / size), floor_i32(v / size));
            let (du, dv) = (u - iu as f32 * size, v - iv as f32 * size);
            if du < 0.006 || dv < 0.006 {
                return scale(GROUT, 0.9 + 0.1 * fine);
            }
            let base = self.base;
            let tone = 0.9 + 0.2 * lattice(h ^ 9, iu, iv);
            let marble = value_noise(h, u * 6.0, v * 6.0);
            let speckle = lattice(h ^ 0x77, floor_i32(u * 120.0), floor_i32(v * 120.0));
            scale(base, tone * (0.8 + 0.15 * marble + 0.1 * speckle))
        }
    }

    /// Paint with a faint texture and a round lamp every 2.5 m.
    fn ceiling(&self, uv: [f32; 2]) -> Rgb {
        let h = self.hashed;
        let (u, v) = (uv[0], uv[1]);
        let du = fract(u / 2.5) * 2.5 - 1.25;
        let dv = fract(v / 2.5) * 2.5 - 1.25;
        let r2 = du * du + dv * dv;
        if r2 < 0.04 {
            return LAMP;
        }
        let paint = self.base;
        if r2 < 0.0484 {
            return scale(paint, 0.6);
        }
        let fine = lattice(h ^ 0xabcd, floor_i32(u * 200.0), floor_i32(v * 200.0));
        scale(
            paint,
            0.95 + 0.04 * value_noise(h, u * 2.0, v * 2.0) + 0.03 * fine,
        )
    }

    /// Paint with a skirting board at the foot and, in some 1.7 m stretches, a framed print.
    fn wall(&self, uv: [f32; 2], vertical: bool) -> Rgb {
        let h = self.hashed;
        let (u, v) = (uv[0], uv[1]);
        let fine = lattice(h ^ 0xabcd, floor_i32(u * 200.0), floor_i32(v * 200.0));
        let paint = self.base;
        let plaster = scale(paint, 0.9 + 0.07 * value_noise(h, u * 3.0, v * 3.0) + 0.05 * fine);
        if !vertical {
            return plaster;
        }
        if v < 0.1 {
            let board = if (h >> 3) & 1 == 0 { grey(238.0) } else { WOOD_DARK };
            let shade = if v >= 0.09 { 0.7 } else { 0.92 + 0.08 * fine };
            return scale(board, shade);
        }
        let k = floor_i32(u / 1.7);
        let x = u - k as f32 * 1.7;
        if lattice(h ^ 21, k, 0) > 0.5 && (0.45..1.25).contains(&x) && (1.15..1.75).contains(&v) {
            if !(0.48..1.22).contains(&x) || !(1.18..1.72).contains(&v) {
                return FRAME;
            }
            // The print: two colours in posterised noise, which gives it edges of its own.
            let cell = hash(h ^ (k as u32).wrapping_mul(0x2545_f491));
            let t = value_noise(cell, x * 8.0, v * 8.0);
            let bands = floor_i32(t * 4.0) as f32 * 0.25;
            return mix(colour_of(hash(cell ^ 11)), colour_of(hash(cell ^ 12)), bands);
        }
        plaster
    }

    /// Wood grain, woven fabric or a panelled front with grooves, by seed.
    fn furniture(&self, uv: [f32; 2], vertical: bool) -> Rgb {
        let h = self.hashed;
        let (u, v) = (uv[0], uv[1]);
        match h % 3 {
            0 => {
                let rings = (v * 0.5 + value_noise(h, u * 1.5, v * 0.4) * 2.5) * 7.0;
                let band = fract(rings);
                let fine = lattice(h ^ 0xabcd, floor_i32(u * 300.0), floor_i32(v * 60.0));
                let wood = self.base;
                scale(wood, 0.6 + 0.3 * band * band + 0.1 * fine)
            }
            1 => {
                let weave = (floor_i32(u * 250.0) + floor_i32(v * 250.0)) & 1;
                let folds = value_noise(h, u * 4.0, v * 4.0);
                let cloth = self.base;
                scale(cloth, 0.7 + 0.25 * folds + 0.06 * weave as f32)
            }
            _ => {
                let fine = lattice(h ^ 0xabcd, floor_i32(u * 200.0), floor_i32(v * 200.0));
                let groove = fract(u / 0.45) < 0.025 || (vertical && fract(v / 0.4) < 0.03);
                let panel = scale(self.c0, 0.85 + 0.1 * fine);
                if groove { scale(panel, 0.5) } else { panel }
            }
        }
    }
}

/// The `smooth` colour of a surface point (see [`Texture`]).
pub fn texture_rgb(seed: u32, uv: [f32; 2]) -> [u8; 3] {
    Texture::new(seed, Look::Smooth).rgb(uv, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn textures_are_deterministic_and_distinct() {
        assert_eq!(texture_rgb(7, [1.25, 0.5]), texture_rgb(7, [1.25, 0.5]));
        let differs = (0..50)
            .filter(|&s| texture_rgb(s, [0.3, 0.7]) != texture_rgb(s + 1, [0.3, 0.7]))
            .count();
        assert!(differs > 45);
        // Texture varies within a surface (matchers need texture, not flat colour).
        let values: std::collections::HashSet<[u8; 3]> = (0..100)
            .map(|i| texture_rgb(11, [i as f32 * 0.037, i as f32 * 0.011]))
            .collect();
        assert!(values.len() > 50);
    }

    /// Mean absolute difference between neighbouring samples `step` metres apart along a line.
    fn roughness(texture: &Texture, step: f32, vertical: bool) -> f32 {
        let n = 2000;
        let sample = |i: usize| {
            let t = i as f32 * step;
            let rgb = texture.rgb([0.13 + t, 0.2 + t * 0.61], vertical);
            rgb.iter().map(|&c| f32::from(c)).sum::<f32>()
        };
        (0..n).map(|i| (sample(i + 1) - sample(i)).abs()).sum::<f32>() / n as f32
    }

    #[test]
    fn interior_looks_have_more_fine_detail_than_smooth_ones() {
        for look in [Look::Floor, Look::Wall, Look::Furniture] {
            let (mut interior, mut smooth) = (0.0, 0.0);
            for seed in 0..24 {
                interior += roughness(&Texture::new(seed, look), 0.004, true);
                smooth += roughness(&Texture::new(seed, Look::Smooth), 0.004, true);
            }
            assert!(interior > 1.5 * smooth, "{look:?}: {interior} vs smooth {smooth}");
        }
    }

    #[test]
    fn walls_have_skirting_and_some_have_prints() {
        let mut prints = 0;
        for seed in 0..40 {
            let t = Texture::new(seed, Look::Wall);
            // The skirting board's colour differs from the paint above it.
            let board = t.rgb([0.5, 0.05], true);
            let paint = t.rgb([0.5, 0.5], true);
            assert_ne!(board, paint, "seed {seed}");
            // A frame is dark wherever it is drawn.
            let frame = t.rgb([0.46, 1.4], true);
            if frame == [42, 36, 30] {
                prints += 1;
                assert_eq!(t.rgb([1.23, 1.4], true), frame);
            }
            // No skirting on a wall's top face.
            assert_ne!(t.rgb([0.5, 0.05], false), board, "seed {seed}");
        }
        assert!(
            (8..=32).contains(&prints),
            "{prints} of 40 walls with a print at 0–1.7 m"
        );
    }

    #[test]
    fn styles_parse_by_name() {
        for style in [TextureStyle::Interior, TextureStyle::Smooth] {
            assert_eq!(style.name().parse::<TextureStyle>(), Ok(style));
        }
        assert!(
            "shiny"
                .parse::<TextureStyle>()
                .unwrap_err()
                .contains("interior or smooth")
        );
        assert_eq!(Look::of(TextureStyle::Smooth, Category::Wall), Look::Smooth);
        assert_eq!(Look::of(TextureStyle::Interior, Category::Wall), Look::Wall);
        assert_eq!(Look::of(TextureStyle::Interior, Category::Sofa), Look::Furniture);
    }
}
