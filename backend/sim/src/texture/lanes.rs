//! [`Texture::rgb`] for eight points of one surface at once: the same formulas, operation for
//! operation, written as loops over lanes so that the compiler turns them into vector code where
//! the caller runs with wide instructions (the renderer dispatches through `pulp`). Per-point
//! branches become selections between both sides, so every lane gives the bits the scalar code
//! gives (a property test holds them equal).

use super::{FRAME, GROUT, LAMP, Look, Rgb, Texture, WOOD_DARK, grey, hash, scale};

/// Points per call.
pub const LANES: usize = 8;

type F = [f32; LANES];
type I = [i32; LANES];
/// Colours of the lanes, a channel at a time (red, green, blue), so that colour arithmetic is
/// vector arithmetic too.
type C = [F; 3];

#[inline(always)]
fn map<T: Copy, R: Copy + Default>(a: [T; LANES], f: impl Fn(T) -> R) -> [R; LANES] {
    let mut out = [R::default(); LANES];
    for l in 0..LANES {
        out[l] = f(a[l]);
    }
    out
}

#[inline(always)]
fn zip<A: Copy, B: Copy, R: Copy + Default>(
    a: [A; LANES],
    b: [B; LANES],
    f: impl Fn(A, B) -> R,
) -> [R; LANES] {
    let mut out = [R::default(); LANES];
    for l in 0..LANES {
        out[l] = f(a[l], b[l]);
    }
    out
}

/// `floor_i32` of every lane. Float-to-integer conversions do not vectorise (Rust's saturate), so
/// where every lane is below 2²² in size the floor is found by adding 1.5·2²³, which rounds to
/// the nearest integer and leaves it in the low mantissa bits, then stepping down one where that
/// rounded up: exact there, the same integers as `floor_i32`; other lanes (or NaN) take it lane by
/// lane.
#[inline(always)]
fn floor8(x: F) -> I {
    const MAGIC: f32 = 12_582_912.0; // 1.5·2²³, bits 0x4B40_0000
    let small = x.iter().fold(true, |ok, &x| ok & (x.abs() < 4_194_304.0));
    if !small {
        return map(x, super::floor_i32);
    }
    map(x, |x| {
        let mut m = x + MAGIC;
        if m - MAGIC > x {
            m -= 1.0;
        }
        m.to_bits() as i32 - MAGIC.to_bits() as i32
    })
}

/// [`super::lattice`] of each lane's cell, one seed for all lanes.
#[inline(always)]
fn lattice8(seed: u32, i: I, j: I) -> F {
    lattice8_seeds([seed; LANES], i, j)
}

/// [`super::lattice`] of each lane's cell with its own seed.
#[inline(always)]
fn lattice8_seeds(seed: [u32; LANES], i: I, j: I) -> F {
    let mut out = [0f32; LANES];
    for l in 0..LANES {
        out[l] = super::lattice(seed[l], i[l], j[l]);
    }
    out
}

/// The lattice value of each lane's cell of a grid of `per_metre` cells per metre along `u` and
/// `v`: `lattice(seed, floor_i32(u · per_metre[0]), floor_i32(v · per_metre[1]))`.
#[inline(always)]
fn cell8(seed: u32, u: F, v: F, per_metre: [f32; 2]) -> F {
    lattice8(
        seed,
        floor8(map(u, |u| u * per_metre[0])),
        floor8(map(v, |v| v * per_metre[1])),
    )
}

/// [`super::fract`] of every lane.
#[inline(always)]
fn fract8(x: F) -> F {
    zip(x, floor8(x), |x, i| x - i as f32)
}

/// [`super::value_noise`] with one seed per lane, operation for operation.
#[inline(always)]
fn value_noise8(seed: [u32; LANES], x: F, y: F) -> F {
    let (i, j) = (floor8(x), floor8(y));
    let smooth = |f: f32| f * f * (3.0 - 2.0 * f);
    let sx = map(zip(x, i, |x, i| x - i as f32), smooth);
    let sy = map(zip(y, j, |y, j| y - j as f32), smooth);
    let (i1, j1) = (map(i, |i| i + 1), map(j, |j| j + 1));
    let (a, b) = (lattice8_seeds(seed, i, j), lattice8_seeds(seed, i1, j));
    let (c, d) = (lattice8_seeds(seed, i, j1), lattice8_seeds(seed, i1, j1));
    let mut out = [0f32; LANES];
    for l in 0..LANES {
        let top = a[l] + (b[l] - a[l]) * sx[l];
        let bottom = c[l] + (d[l] - c[l]) * sx[l];
        out[l] = top + (bottom - top) * sy[l];
    }
    out
}

#[inline(always)]
fn select(keep: [bool; LANES], a: C, b: C) -> C {
    let mut out = b;
    for k in 0..3 {
        for l in 0..LANES {
            out[k][l] = if keep[l] { a[k][l] } else { b[k][l] };
        }
    }
    out
}

/// One colour in every lane.
#[inline(always)]
fn splat(c: Rgb) -> C {
    [[c[0]; LANES], [c[1]; LANES], [c[2]; LANES]]
}

/// [`super::mix`] of two colours by each lane's `t`.
#[inline(always)]
fn mix8(a: Rgb, b: Rgb, t: F) -> C {
    mix8_lanes(splat(a), splat(b), t)
}

/// [`super::mix`] of each lane's two colours by its `t`.
#[inline(always)]
fn mix8_lanes(a: C, b: C, t: F) -> C {
    let mut out = [[0f32; LANES]; 3];
    for k in 0..3 {
        for l in 0..LANES {
            out[k][l] = a[k][l] + (b[k][l] - a[k][l]) * t[l];
        }
    }
    out
}

/// [`super::scale`] of one colour by each lane's factor.
#[inline(always)]
fn scale8(c: Rgb, f: F) -> C {
    [map(f, |f| c[0] * f), map(f, |f| c[1] * f), map(f, |f| c[2] * f)]
}

/// [`super::scale`] of each lane's colour by one factor.
#[inline(always)]
fn scale_lanes(c: C, f: f32) -> C {
    [map(c[0], |v| v * f), map(c[1], |v| v * f), map(c[2], |v| v * f)]
}

impl Texture {
    /// [`Self::rgb`] of `LANES` points (`u[l], v[l]`) of this surface.
    #[inline(always)]
    pub fn rgb_lanes(&self, u: F, v: F, vertical: bool) -> [[u8; 3]; LANES] {
        let c = match self.look {
            Look::Smooth => self.smooth_lanes(u, v),
            Look::Floor => self.floor_lanes(u, v),
            Look::Ceiling => self.ceiling_lanes(u, v),
            Look::Wall => self.wall_lanes(u, v, vertical),
            Look::Furniture => self.furniture_lanes(u, v, vertical),
        };
        let byte = |v: f32| v.clamp(0.0, 255.0) as u8;
        let mut out = [[0u8; 3]; LANES];
        for l in 0..LANES {
            out[l] = [byte(c[0][l]), byte(c[1][l]), byte(c[2][l])];
        }
        out
    }

    #[inline(always)]
    fn smooth_lanes(&self, u: F, v: F) -> C {
        let h = self.hashed;
        let mut t = value_noise8([h; LANES], map(u, |u| u * self.scale), map(v, |v| v * self.scale));
        let grain = cell8(h ^ 0xabcd, u, v, [50.0, 50.0]);
        match h % 3 {
            1 => {
                let s = zip(u, v, |u, v| (u + v * 0.3) * (4.0 + (h % 7) as f32));
                let stripes = map(s, |s| s - super::floor_i32(s) as f32);
                t = zip(t, stripes, |t, stripes| 0.7 * t + 0.3 * f32::from(stripes > 0.5));
            }
            2 => {
                let tile = zip(
                    floor8(map(u, |u| u * 3.0)),
                    floor8(map(v, |v| v * 3.0)),
                    |a, b| (a + b) & 1,
                );
                t = zip(t, tile, |t, tile| 0.75 * t + 0.25 * tile as f32);
            }
            _ => {}
        }
        let k = zip(t, grain, |t, grain| (t * 0.85 + grain * 0.15).clamp(0.0, 1.0));
        mix8(self.c0, self.c1, k)
    }

    #[inline(always)]
    fn floor_lanes(&self, u: F, v: F) -> C {
        let h = self.hashed;
        let fine = cell8(h ^ 0xabcd, u, v, [100.0, 25.0]);
        if h & 1 == 0 {
            let width = 0.14 + ((h >> 4) & 7) as f32 * 0.01;
            let length = 1.0 + ((h >> 7) & 3) as f32 * 0.3;
            let i = floor8(map(u, |u| u / width));
            let across = zip(u, i, |u, i| u / width - i as f32);
            let lift = map(i, |i| super::lattice(h ^ 3, i, 0));
            let shifted = zip(v, lift, |v, lift| (v + lift * length) / length);
            let j = floor8(shifted);
            let along = zip(shifted, j, |s, j| (s - j as f32) * length);
            let tone = lattice8(h ^ 5, i, j);
            let streaks = value_noise8([h ^ 0x1234; LANES], map(u, |u| u * 40.0), map(v, |v| v * 2.0));
            let wood = self.base;
            let mut t = [0f32; LANES];
            for l in 0..LANES {
                t[l] = 0.35 * tone[l] + 0.45 * streaks[l] + 0.2 * fine[l];
            }
            let c = mix8(scale(wood, 0.7), wood, t);
            let joint = zip(across, along, |a, b| a < 0.03 || b < 0.004);
            select(joint, scale_lanes(c, 0.45), c)
        } else {
            let size = 0.3 + ((h >> 4) & 3) as f32 * 0.1;
            let (iu, iv) = (floor8(map(u, |u| u / size)), floor8(map(v, |v| v / size)));
            let du = zip(u, iu, |u, iu| u - iu as f32 * size);
            let dv = zip(v, iv, |v, iv| v - iv as f32 * size);
            let grout = scale8(GROUT, map(fine, |fine| 0.9 + 0.1 * fine));
            let tone = map(lattice8(h ^ 9, iu, iv), |t| 0.9 + 0.2 * t);
            let marble = value_noise8([h; LANES], map(u, |u| u * 6.0), map(v, |v| v * 6.0));
            let speckle = cell8(h ^ 0x77, u, v, [120.0, 120.0]);
            let mut k = [0f32; LANES];
            for l in 0..LANES {
                k[l] = tone[l] * (0.8 + 0.15 * marble[l] + 0.1 * speckle[l]);
            }
            let tile = scale8(self.base, k);
            let joint = zip(du, dv, |du, dv| du < 0.006 || dv < 0.006);
            select(joint, grout, tile)
        }
    }

    #[inline(always)]
    fn ceiling_lanes(&self, u: F, v: F) -> C {
        let h = self.hashed;
        let du = map(fract8(map(u, |u| u / 2.5)), |f| f * 2.5 - 1.25);
        let dv = map(fract8(map(v, |v| v / 2.5)), |f| f * 2.5 - 1.25);
        let r2 = zip(du, dv, |du, dv| du * du + dv * dv);
        let paint = self.base;
        let fine = cell8(h ^ 0xabcd, u, v, [200.0, 200.0]);
        let noise = value_noise8([h; LANES], map(u, |u| u * 2.0), map(v, |v| v * 2.0));
        let c = scale8(
            paint,
            zip(noise, fine, |noise, fine| 0.95 + 0.04 * noise + 0.03 * fine),
        );
        let c = select(map(r2, |r2| r2 < 0.0484), splat(scale(paint, 0.6)), c);
        select(map(r2, |r2| r2 < 0.04), splat(LAMP), c)
    }

    #[inline(always)]
    fn wall_lanes(&self, u: F, v: F, vertical: bool) -> C {
        let h = self.hashed;
        let fine = cell8(h ^ 0xabcd, u, v, [200.0, 200.0]);
        let paint = self.base;
        let noise = value_noise8([h; LANES], map(u, |u| u * 3.0), map(v, |v| v * 3.0));
        let plaster = scale8(
            paint,
            zip(noise, fine, |noise, fine| 0.9 + 0.07 * noise + 0.05 * fine),
        );
        if !vertical {
            return plaster;
        }
        let board_colour = if (h >> 3) & 1 == 0 { grey(238.0) } else { WOOD_DARK };
        let board = scale8(
            board_colour,
            zip(
                v,
                fine,
                |v, fine| if v >= 0.09 { 0.7 } else { 0.92 + 0.08 * fine },
            ),
        );
        let k = floor8(map(u, |u| u / 1.7));
        let x = zip(u, k, |u, k| u - k as f32 * 1.7);
        let hung = map(k, |k| super::lattice(h ^ 21, k, 0) > 0.5);
        let mut in_print = [false; LANES];
        let mut on_frame = [false; LANES];
        for l in 0..LANES {
            in_print[l] = hung[l] && (0.45..1.25).contains(&x[l]) && (1.15..1.75).contains(&v[l]);
            on_frame[l] = !(0.48..1.22).contains(&x[l]) || !(1.18..1.72).contains(&v[l]);
        }
        let skirting = map(v, |v| v < 0.1);
        if !in_print.contains(&true) {
            // Most of a wall holds no print: its colours (six hashes a lane) are not needed.
            return select(skirting, board, plaster);
        }
        // The print: two colours in posterised noise, one cell seed per lane.
        let cell = map(k, |k| hash(h ^ (k as u32).wrapping_mul(0x2545_f491)));
        let t = value_noise8(cell, map(x, |x| x * 8.0), map(v, |v| v * 8.0));
        let bands = map(t, |t| super::floor_i32(t * 4.0) as f32 * 0.25);
        let colours = |salt: u32| {
            let mut c = [[0f32; LANES]; 3];
            for l in 0..LANES {
                let rgb = super::colour_of(hash(cell[l] ^ salt));
                for k in 0..3 {
                    c[k][l] = rgb[k];
                }
            }
            c
        };
        let print = mix8_lanes(colours(11), colours(12), bands);
        let picture = select(on_frame, splat(FRAME), print);
        let c = select(in_print, picture, plaster);
        select(skirting, board, c)
    }

    #[inline(always)]
    fn furniture_lanes(&self, u: F, v: F, vertical: bool) -> C {
        let h = self.hashed;
        match h % 3 {
            0 => {
                let bend = value_noise8([h; LANES], map(u, |u| u * 1.5), map(v, |v| v * 0.4));
                let band = fract8(zip(v, bend, |v, bend| (v * 0.5 + bend * 2.5) * 7.0));
                let fine = cell8(h ^ 0xabcd, u, v, [300.0, 60.0]);
                scale8(
                    self.base,
                    zip(band, fine, |band, fine| 0.6 + 0.3 * band * band + 0.1 * fine),
                )
            }
            1 => {
                let weave = zip(
                    floor8(map(u, |u| u * 250.0)),
                    floor8(map(v, |v| v * 250.0)),
                    |a, b| (a + b) & 1,
                );
                let folds = value_noise8([h; LANES], map(u, |u| u * 4.0), map(v, |v| v * 4.0));
                scale8(
                    self.base,
                    zip(folds, weave, |folds, weave| {
                        0.7 + 0.25 * folds + 0.06 * weave as f32
                    }),
                )
            }
            _ => {
                let fine = cell8(h ^ 0xabcd, u, v, [200.0, 200.0]);
                let across = fract8(map(u, |u| u / 0.45));
                let down = fract8(map(v, |v| v / 0.4));
                let groove = zip(across, down, |a, d| a < 0.025 || (vertical && d < 0.03));
                let panel = scale8(self.base, map(fine, |fine| 0.85 + 0.1 * fine));
                select(groove, scale_lanes(panel, 0.5), panel)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use proptest::prelude::*;

    struct Lanes<'t> {
        texture: &'t Texture,
        u: F,
        v: F,
        vertical: bool,
    }

    impl pulp::WithSimd for Lanes<'_> {
        type Output = [[u8; 3]; LANES];

        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _simd: S) -> Self::Output {
            self.texture.rgb_lanes(self.u, self.v, self.vertical)
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]
        /// The lanes' floor is `floor_i32`'s, in range and out of it.
        #[test]
        fn lane_floor_equals_the_scalar_floor(xs in prop::collection::vec(prop_oneof![
            -5.0e6f32..5.0e6, -10.0f32..10.0, (-4000i32..4000).prop_map(|i| i as f32),
            (-4000i32..4000).prop_map(|i| i as f32 + 0.5), Just(f32::NAN), Just(-0.0f32),
        ], LANES)) {
            let mut x = [0f32; LANES];
            x.copy_from_slice(&xs);
            let lanes = floor8(x);
            for l in 0..LANES {
                prop_assert_eq!(lanes[l], crate::texture::floor_i32(x[l]), "{}", x[l]);
            }
        }

        /// Eight points at once give the scalar colours, bit for bit, for every look.
        #[test]
        fn lanes_equal_the_scalar_texture(
            seed in any::<u32>(),
            look in 0usize..5,
            vertical in any::<bool>(),
            points in prop::collection::vec((-40.0f32..40.0, -3.0f32..6.0), LANES),
        ) {
            let look = [Look::Smooth, Look::Floor, Look::Ceiling, Look::Wall, Look::Furniture][look];
            let texture = Texture::new(seed, look);
            let (mut u, mut v) = ([0f32; LANES], [0f32; LANES]);
            for (l, (a, b)) in points.iter().enumerate() {
                (u[l], v[l]) = (*a, *b);
            }
            // Compiled for each instruction set, as the renderer runs it.
            for path in mnav_core::simd::SimdPath::available() {
                let lanes = path.dispatch(Lanes { texture: &texture, u, v, vertical });
                for l in 0..LANES {
                    prop_assert_eq!(lanes[l], texture.rgb([u[l], v[l]], vertical), "{:?} lane {} at {:?}", path, l, (u[l], v[l]));
                }
            }
        }
    }
}
