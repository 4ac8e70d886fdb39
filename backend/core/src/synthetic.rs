//! Deterministic synthetic teach runs with exact geometry, for tests and benchmarks.
//!
//! A level pinhole camera drives a rounded-rectangle loop inside one large room (30 × 36 m, 3 m high,
//! like the paper's office floor) with a grid of square pillars. Pointmaps are ray-cast exactly
//! (vertical walls are hit per image column, floor and ceiling per pixel), and correspondences come
//! from projecting sampled pixels into later frames with an occlusion test, then a seeded random
//! subset of the requested size is kept, so node counts can be set to the paper's scales.

use crate::geometry::{ImageSize, PairMatches, Pixel, Point3, Pointmap, TeachRun};
use crate::rng::SplitMix64;
use crate::{Goal, Query, ReferenceMatches};

const ROOM_X: f32 = 30.0;
const ROOM_Z: f32 = 36.0;
const ROOM_HEIGHT: f32 = 3.0;
const PILLAR_HALF: f32 = 0.3;
const PILLARS_X: [f32; 3] = [9.0, 15.0, 21.0];
const PILLARS_Z: [f32; 4] = [9.0, 15.0, 21.0, 27.0];
/// The loop: a rectangle inset from the walls with rounded corners.
const LOOP_MIN: (f32, f32) = (4.5, 4.5);
const LOOP_MAX: (f32, f32) = (25.5, 31.5);
const CORNER_RADIUS: f32 = 1.5;

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSpec {
    pub frames: usize,
    pub size: ImageSize,
    pub hfov_degrees: f32,
    pub camera_height: f32,
    /// Distance driven between consecutive frames (metres).
    pub step: f32,
    /// Each frame is matched with this many following frames.
    pub window: usize,
    /// Correspondences kept per pair (before the map's own subsampling).
    pub matches_per_pair: usize,
    pub seed: u64,
}

impl SceneSpec {
    /// A small scene for unit tests: 64×48 images.
    pub fn small(frames: usize) -> Self {
        Self {
            frames,
            size: ImageSize::new(64, 48),
            hfov_degrees: 120.0,
            camera_height: 0.4,
            step: 0.25,
            window: 3,
            matches_per_pair: 200,
            seed: 7,
        }
    }

    /// A scene at the simulator's image size whose node count after the default ×10 subsampling is
    /// close to the paper's Table III (about 125 nodes per frame).
    pub fn paper_scale(frames: usize) -> Self {
        Self {
            frames,
            size: ImageSize::new(320, 240),
            hfov_degrees: 120.0,
            camera_height: 0.4,
            step: 0.17,
            window: 3,
            matches_per_pair: 360,
            seed: 11,
        }
    }

    fn focal(&self) -> f32 {
        (self.size.width as f32 / 2.0) / (self.hfov_degrees.to_radians() / 2.0).tan()
    }
}

/// A camera pose on the floor plane: position (x, z) in the room and heading (radians, 0 = +x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorPose {
    pub x: f32,
    pub z: f32,
    pub heading: f32,
}

impl FloorPose {
    fn forward(&self) -> (f32, f32) {
        (self.heading.cos(), self.heading.sin())
    }
    /// Right of forward when looking down from above with y up.
    fn right(&self) -> (f32, f32) {
        (-self.heading.sin(), self.heading.cos())
    }
}

/// A generated teach run with its ground truth.
#[derive(Debug, Clone)]
pub struct SyntheticScene {
    pub spec: SceneSpec,
    pub run: TeachRun,
    pub poses: Vec<FloorPose>,
    /// A 12×12 pixel region at the centre of the last frame.
    pub goal: Goal,
}

/// Pose at arc length `s` along the loop (wrapping around).
pub fn loop_pose(s: f32) -> FloorPose {
    let r = CORNER_RADIUS;
    let (x0, z0) = LOOP_MIN;
    let (x1, z1) = LOOP_MAX;
    let straight_x = (x1 - x0) - 2.0 * r;
    let straight_z = (z1 - z0) - 2.0 * r;
    let arc = std::f32::consts::FRAC_PI_2 * r;
    let perimeter = 2.0 * (straight_x + straight_z) + 4.0 * arc;
    let mut s = s.rem_euclid(perimeter);
    // Segments in driving order: +x, corner, +z, corner, -x, corner, -z, corner.
    let segments: [(f32, f32, f32, f32); 4] = [
        (x0 + r, z0, 0.0, straight_x),
        (x1, z0 + r, std::f32::consts::FRAC_PI_2, straight_z),
        (x1 - r, z1, std::f32::consts::PI, straight_x),
        (x0, z1 - r, -std::f32::consts::FRAC_PI_2, straight_z),
    ];
    for (sx, sz, heading, len) in segments {
        if s <= len {
            return FloorPose {
                x: sx + heading.cos() * s,
                z: sz + heading.sin() * s,
                heading,
            };
        }
        s -= len;
        if s <= arc {
            let end_x = sx + heading.cos() * len;
            let end_z = sz + heading.sin() * len;
            // Turn left (towards +heading) around a centre on the left of travel.
            let (cx, cz) = (end_x - heading.sin() * r, end_z + heading.cos() * r);
            let turned = s / r;
            let a = heading - std::f32::consts::FRAC_PI_2 + turned;
            return FloorPose {
                x: cx + r * a.cos(),
                z: cz + r * a.sin(),
                heading: heading + turned,
            };
        }
        s -= arc;
    }
    FloorPose {
        x: x0 + r,
        z: z0,
        heading: 0.0,
    }
}

/// Exact pointmap seen from a pose.
pub fn render_pointmap(spec: &SceneSpec, pose: &FloorPose) -> Pointmap {
    let (w, h) = (spec.size.width, spec.size.height);
    let f = spec.focal();
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let (fx, fz) = pose.forward();
    let (rx, rz) = pose.right();
    let mut points = Vec::with_capacity(spec.size.pixel_count());
    let wall_s: Vec<f32> = (0..w)
        .map(|u| {
            let a = (u as f32 + 0.5 - cx) / f;
            let dir = (a * rx + fx, a * rz + fz);
            wall_hit(pose.x, pose.z, dir)
        })
        .collect();
    for v in 0..h {
        let b = (v as f32 + 0.5 - cy) / f;
        let s_vertical = if b > 0.0 {
            spec.camera_height / b
        } else if b < 0.0 {
            (ROOM_HEIGHT - spec.camera_height) / -b
        } else {
            f32::INFINITY
        };
        for (u, &s_wall) in wall_s.iter().enumerate() {
            let a = (u as f32 + 0.5 - cx) / f;
            let s = s_wall.min(s_vertical);
            points.push([a * s, b * s, s]);
        }
    }
    Pointmap::new(spec.size, points).unwrap_or_else(|_| Pointmap::invalid(spec.size))
}

/// Ray parameter at which a horizontal ray from (x, z) along `dir` leaves the room or enters a pillar.
fn wall_hit(x: f32, z: f32, dir: (f32, f32)) -> f32 {
    let mut best = f32::INFINITY;
    // Room interior: leave through the nearest wall.
    for (o, d, lo, hi) in [(x, dir.0, 0.0, ROOM_X), (z, dir.1, 0.0, ROOM_Z)] {
        if d > 0.0 {
            best = best.min((hi - o) / d);
        } else if d < 0.0 {
            best = best.min((lo - o) / d);
        }
    }
    for &px in &PILLARS_X {
        for &pz in &PILLARS_Z {
            if let Some(t) = slab_entry(
                x,
                z,
                dir,
                (px - PILLAR_HALF, pz - PILLAR_HALF),
                (px + PILLAR_HALF, pz + PILLAR_HALF),
            ) && t < best
            {
                best = t;
            }
        }
    }
    best
}

fn slab_entry(x: f32, z: f32, dir: (f32, f32), lo: (f32, f32), hi: (f32, f32)) -> Option<f32> {
    let mut t0 = 0.0f32;
    let mut t1 = f32::INFINITY;
    for (o, d, l, h) in [(x, dir.0, lo.0, hi.0), (z, dir.1, lo.1, hi.1)] {
        if d.abs() < 1e-12 {
            if o < l || o > h {
                return None;
            }
        } else {
            let (a, b) = ((l - o) / d, (h - o) / d);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
    }
    (t0 <= t1 && t0 > 0.0).then_some(t0)
}

/// World point (x, y up, z) of a camera-frame point seen from a pose.
fn to_world(spec: &SceneSpec, pose: &FloorPose, p: &Point3) -> Point3 {
    let (fx, fz) = pose.forward();
    let (rx, rz) = pose.right();
    [
        pose.x + p[0] * rx + p[2] * fx,
        spec.camera_height - p[1],
        pose.z + p[0] * rz + p[2] * fz,
    ]
}

fn to_camera(spec: &SceneSpec, pose: &FloorPose, w: &Point3) -> Point3 {
    let (fx, fz) = pose.forward();
    let (rx, rz) = pose.right();
    let (dx, dz) = (w[0] - pose.x, w[2] - pose.z);
    [dx * rx + dz * rz, spec.camera_height - w[1], dx * fx + dz * fz]
}

/// Pixels of `a` that are visible in `b`, as `(pixel in a, pixel in b)`, sampled on a grid.
pub fn project_matches(
    spec: &SceneSpec,
    a: (&Pointmap, &FloorPose),
    b: (&Pointmap, &FloorPose),
    grid_stride: u32,
) -> Vec<(Pixel, Pixel)> {
    project_matches_between(spec, a, spec, b, grid_stride)
}

/// Keeps a seeded random subset of at most `n` items, in their original order.
fn subset<T: Clone>(items: &[T], n: usize, rng: &mut SplitMix64) -> Vec<T> {
    if items.len() <= n {
        return items.to_vec();
    }
    let mut idx: Vec<usize> = (0..items.len()).collect();
    for i in 0..n {
        let j = i + rng.below(items.len() - i);
        idx.swap(i, j);
    }
    let mut keep = idx[..n].to_vec();
    keep.sort_unstable();
    keep.into_iter().map(|i| items[i].clone()).collect()
}

/// Generates the teach run.
pub fn synthetic_teach_run(spec: &SceneSpec) -> SyntheticScene {
    let poses: Vec<FloorPose> = (0..spec.frames)
        .map(|t| loop_pose(t as f32 * spec.step))
        .collect();
    let pointmaps: Vec<Pointmap> = poses.iter().map(|p| render_pointmap(spec, p)).collect();
    let mut rng = SplitMix64::new(spec.seed);
    let stride = grid_stride_for(spec);
    let mut pairs = Vec::new();
    for a in 0..spec.frames {
        for b in a + 1..(a + 1 + spec.window).min(spec.frames) {
            let all = project_matches(
                spec,
                (&pointmaps[a], &poses[a]),
                (&pointmaps[b], &poses[b]),
                stride,
            );
            let matches = subset(&all, spec.matches_per_pair, &mut rng);
            pairs.push(PairMatches {
                frame_a: a as u32,
                frame_b: b as u32,
                matches,
            });
        }
    }
    let (w, h) = (spec.size.width, spec.size.height);
    let half = 6.min(w / 2).min(h / 2);
    let goal_pixels = (h / 2 - half..h / 2 + half)
        .flat_map(|y| (w / 2 - half..w / 2 + half).map(move |x| Pixel::new(x, y)))
        .collect();
    let goal = Goal {
        frame: spec.frames.saturating_sub(1) as u32,
        pixels: goal_pixels,
    };
    SyntheticScene {
        spec: spec.clone(),
        run: TeachRun {
            pointmaps,
            confidences: Vec::new(),
            pairs,
        },
        poses,
        goal,
    }
}

/// Grid spacing that yields a few times more candidates than the matches wanted.
fn grid_stride_for(spec: &SceneSpec) -> u32 {
    let pixels = spec.size.pixel_count() as f32;
    let wanted = (spec.matches_per_pair.max(1) * 4) as f32;
    ((pixels / wanted).sqrt().floor() as u32).clamp(1, 16)
}

/// A query near teach frame `near`: the pose displaced sideways by `lateral` metres and turned by
/// `turn` radians, rendered at `size`, matched (up to `matches_per_reference` pixels each) against
/// teach frames `near - radius ..= near + radius`.
pub fn synthetic_query(
    scene: &SyntheticScene,
    near: usize,
    lateral: f32,
    turn: f32,
    size: ImageSize,
    radius: usize,
    matches_per_reference: usize,
) -> Query {
    let base = scene.poses[near.min(scene.poses.len().saturating_sub(1))];
    let (rx, rz) = base.right();
    let pose = FloorPose {
        x: base.x + rx * lateral,
        z: base.z + rz * lateral,
        heading: base.heading + turn,
    };
    let mut query_spec = scene.spec.clone();
    query_spec.size = size;
    // Keep the same field of view at another resolution.
    let pointmap = render_pointmap(&query_spec, &pose);
    let mut rng = SplitMix64::new(scene.spec.seed ^ 0x0051_5545_5259);
    let stride = grid_stride_for(&SceneSpec {
        matches_per_pair: matches_per_reference,
        ..query_spec.clone()
    });
    let lo = near.saturating_sub(radius);
    let hi = (near + radius).min(scene.poses.len().saturating_sub(1));
    let references = (lo..=hi)
        .map(|r| {
            let all = project_matches_between(
                &query_spec,
                (&pointmap, &pose),
                &scene.spec,
                (&scene.run.pointmaps[r], &scene.poses[r]),
                stride,
            );
            ReferenceMatches {
                frame: r as u32,
                matches: subset(&all, matches_per_reference, &mut rng),
            }
        })
        .collect();
    Query { pointmap, references }
}

/// [`project_matches`] for two cameras of different resolution (same field of view). Each sampled
/// pixel of `a` is moved to the world, projected into `b` and kept when `b` sees the same depth there.
fn project_matches_between(
    spec_a: &SceneSpec,
    a: (&Pointmap, &FloorPose),
    spec_b: &SceneSpec,
    b: (&Pointmap, &FloorPose),
    grid_stride: u32,
) -> Vec<(Pixel, Pixel)> {
    let f = spec_b.focal();
    let (cx, cy) = (spec_b.size.width as f32 / 2.0, spec_b.size.height as f32 / 2.0);
    let offset = grid_stride / 2;
    let mut out = Vec::new();
    for v in (offset..a.0.height()).step_by(grid_stride as usize) {
        for u in (offset..a.0.width()).step_by(grid_stride as usize) {
            let Some(p) = a.0.get(Pixel::new(u, v)) else {
                continue;
            };
            let q = to_camera(spec_b, b.1, &to_world(spec_a, a.1, &p));
            if q[2] < 0.05 {
                continue;
            }
            let ub = (f * q[0] / q[2] + cx - 0.5).round();
            let vb = (f * q[1] / q[2] + cy - 0.5).round();
            if ub < 0.0 || vb < 0.0 || ub >= spec_b.size.width as f32 || vb >= spec_b.size.height as f32 {
                continue;
            }
            let pb = Pixel::new(ub as u32, vb as u32);
            match b.0.get(pb) {
                Some(seen) if (seen[2] - q[2]).abs() < 0.05 + 0.03 * q[2] => out.push((Pixel::new(u, v), pb)),
                _ => {}
            }
        }
    }
    out
}

/// A query beside teach frame `near` (displaced 0.15 m, turned 0.1 rad) matched against that frame
/// alone, with its matched pixels costed through the map (Eq. 3): the sources of the query's dense
/// costmap (Eq. 5). Benchmarks time the dense step on exactly this input.
pub fn costed_query(
    scene: &SyntheticScene,
    map: &crate::PixelMap,
    costs: &crate::NodeCosts,
    size: ImageSize,
    near: usize,
    matched: usize,
) -> (Query, crate::CostSources) {
    let query = synthetic_query(scene, near, 0.15, 0.1, size, 0, matched);
    let Some(reference) = query.references.first() else {
        return (query, crate::CostSources::default());
    };
    let frame_pointmap = &scene.run.pointmaps[reference.frame as usize];
    let map_pixels: Vec<Pixel> = reference.matches.iter().map(|m| m.1).collect();
    let bridged = map.bridging_costs(reference.frame, frame_pointmap, &map_pixels, costs);
    let (points, source_costs): (Vec<Point3>, Vec<f32>) = reference
        .matches
        .iter()
        .zip(&bridged)
        .filter_map(|(m, &c)| query.pointmap.get(m.0).map(|p| (p, c)))
        .unzip();
    let sources = crate::CostSources::new(&points, &source_costs);
    (query, sources)
}
