//! Ad-hoc comparison of feature candidates for mnav-rgbd on simulator frames (docs/rgbd-matcher.md).
//! Modes: default (raw mutual-NN matches; RATIO, CAP override 0.8 / 64), E2E=1 (the whole mnav-rgbd
//! pipeline with each candidate's features), MAP=1 (a 200-frame map build with mnav-rgbd's defaults).
use std::time::Instant;

use mnav_sim::house::{HouseSize, procedural_house};
use mnav_sim::render::{CameraSpec, Frame, Pose2, Renderer, camera_to_world, world_to_camera};
use mnav_sim::robot::RobotSpec;

struct Feats {
    xy: Vec<[f32; 2]>,
    desc: Vec<[u8; 32]>,
}

fn gray(f: &Frame) -> Vec<u8> {
    f.rgb
        .chunks_exact(3)
        .map(|p| ((77 * p[0] as u32 + 150 * p[1] as u32 + 29 * p[2] as u32) >> 8) as u8)
        .collect()
}

fn hamming(a: &[u8; 32], b: &[u8; 32]) -> u32 {
    let mut d = 0;
    for k in 0..4 {
        let x = u64::from_le_bytes(a[8 * k..8 * k + 8].try_into().unwrap());
        let y = u64::from_le_bytes(b[8 * k..8 * k + 8].try_into().unwrap());
        d += (x ^ y).count_ones();
    }
    d
}

/// Best and second-best of each a in b.
fn nn(a: &[[u8; 32]], b: &[[u8; 32]]) -> Vec<(usize, u32, u32)> {
    a.iter()
        .map(|da| {
            let (mut best, mut bj, mut second) = (u32::MAX, 0, u32::MAX);
            for (j, db) in b.iter().enumerate() {
                let d = hamming(da, db);
                if d < best {
                    second = best;
                    best = d;
                    bj = j;
                } else if d < second {
                    second = d;
                }
            }
            (bj, best, second)
        })
        .collect()
}

fn mutual(a: &Feats, b: &Feats, ratio: f32, cap: u32) -> Vec<(usize, usize)> {
    let ab = nn(&a.desc, &b.desc);
    let ba = nn(&b.desc, &a.desc);
    let mut out = vec![];
    for (i, &(j, d, d2)) in ab.iter().enumerate() {
        if d <= cap && (d as f32) < ratio * d2 as f32 && ba[j].0 == i {
            out.push((i, j));
        }
    }
    out
}

fn kornia(det: &kornia_imgproc::features::OrbDetector, f: &Frame) -> Feats {
    let size = kornia_image::ImageSize { width: f.width as usize, height: f.height as usize };
    let img = kornia_image::Image::<u8, 1>::new(size, gray(f)).unwrap();
    let o = det.detect_and_extract_u8(&img).unwrap();
    Feats { xy: o.keypoints_xy, desc: o.descriptors }
}

fn improc(f: &Frame, target: usize, pairs: &mut Option<Vec<imageproc::binary_descriptors::brief::TestPair>>) -> Feats {
    let img = image::GrayImage::from_raw(f.width, f.height, gray(f)).unwrap();
    let corners = imageproc::corners::oriented_fast(&img, None, target, 18, Some(7));
    let pts: Vec<imageproc::point::Point<u32>> =
        corners.iter().map(|c| imageproc::point::Point::new(c.corner.x, c.corner.y)).collect();
    let (desc, tp) = imageproc::binary_descriptors::brief::brief(&img, &pts, 256, pairs.as_ref()).unwrap();
    if pairs.is_none() {
        *pairs = Some(tp);
    }
    Feats {
        xy: desc.iter().map(|d| [d.corner.x as f32, d.corner.y as f32]).collect(),
        desc: desc
            .iter()
            .map(|d| {
                let mut o = [0u8; 32];
                o[..16].copy_from_slice(&d.bits[0].to_le_bytes());
                o[16..].copy_from_slice(&d.bits[1].to_le_bytes());
                o
            })
            .collect(),
    }
}

/// Whether a match is right by true geometry: lift a's keypoint, project into b, within 3 px.
fn correct(cam: &CameraSpec, fa: &Frame, pa: &Pose2, pb: &Pose2, ka: [f32; 2], kb: [f32; 2]) -> bool {
    let f = cam.focal();
    let [cx, cy] = cam.principal_point();
    let (u, v) = (ka[0].round() as u32, ka[1].round() as u32);
    let z = fa.depth[(v.min(fa.height - 1) * fa.width + u.min(fa.width - 1)) as usize];
    if !(z.is_finite() && z > 0.0) {
        return false;
    }
    let p = [(ka[0] + 0.5 - cx) / f * z, (ka[1] + 0.5 - cy) / f * z, z];
    let q = world_to_camera(pb, cam.mount_height, &camera_to_world(pa, cam.mount_height, &p));
    if q[2] < 0.05 {
        return false;
    }
    let (ub, vb) = (f * q[0] / q[2] + cx - 0.5, f * q[1] / q[2] + cy - 0.5);
    ((ub - kb[0]).powi(2) + (vb - kb[1]).powi(2)).sqrt() <= 3.0
}

fn main() {
    if std::env::var_os("MAP").is_some() {
        return map_build();
    }
    let robot = RobotSpec::default();
    let cam = CameraSpec::default();
    let mut renderer = Renderer::new();
    // Pairs: (distance, a, b) from free poses of three houses.
    let mut pairs: Vec<(f32, Frame, Frame, Pose2, Pose2)> = vec![];
    for (seed, size) in [(4u64, HouseSize::Small), (9, HouseSize::Small), (21, HouseSize::Medium)] {
        let scene = procedural_house(seed, size);
        let mut found = 0;
        for i in 0..2000 {
            if found >= 4 {
                break;
            }
            let yaw = (i % 7) as f32 * 0.9;
            let p = Pose2 { x: 0.4 + (i % 23) as f32 * 0.37, z: 0.4 + (i / 23) as f32 * 0.41, yaw };
            for (dist, dyaw) in [(0.3f32, 0.1f32), (1.0, 0.25)] {
                // Move along a direction 30° off the heading, turning a little.
                let dir = yaw + 0.5;
                let q = Pose2 { x: p.x + dist * dir.cos(), z: p.z + dist * dir.sin(), yaw: yaw + dyaw };
                let ok = robot.fits(&scene, p.position()) && robot.fits(&scene, q.position());
                if !ok {
                    continue;
                }
                let (mut fa, mut fb) = (Frame::default(), Frame::default());
                renderer.render(&scene, &cam, &p, &mut fa);
                renderer.render(&scene, &cam, &q, &mut fb);
                // Skip views staring at a wall closer than 0.8 m (nothing to match anyway).
                let centre = fa.depth[(120 * 320 + 160) as usize];
                if centre < 0.8 {
                    continue;
                }
                pairs.push((dist, fa, fb, p, q));
                if dist > 0.5 {
                    found += 1;
                }
            }
        }
    }
    println!("pairs: {} (0.3 m: {}, 1 m: {})", pairs.len(), pairs.iter().filter(|p| p.0 < 0.5).count(), pairs.iter().filter(|p| p.0 > 0.5).count());

    type Extract<'a> = Box<dyn FnMut(&Frame) -> Feats + 'a>;
    let mut k8 = kornia_imgproc::features::OrbDetector::default();
    k8.n_keypoints = 500;
    let mut k5 = kornia_imgproc::features::OrbDetector::default();
    k5.n_scales = 5;
    k5.n_keypoints = 500;
    let mut k5b = kornia_imgproc::features::OrbDetector::default();
    k5b.n_scales = 5;
    k5b.n_keypoints = 1000;
    let mut tp500 = None;
    let mut tp1000 = None;
    let candidates: Vec<(&str, Extract)> = vec![
        ("kornia ORB 500 kp, 8 levels", Box::new(|f| kornia(&k8, f))),
        ("kornia ORB 500 kp, 5 levels", Box::new(|f| kornia(&k5, f))),
        ("kornia ORB 1000 kp, 5 levels", Box::new(|f| kornia(&k5b, f))),
        ("imageproc oFAST+BRIEF 500", Box::new(|f| improc(f, 500, &mut tp500))),
        ("imageproc oFAST+BRIEF 1000", Box::new(|f| improc(f, 1000, &mut tp1000))),
    ];
    let e2e = std::env::var_os("E2E").is_some();
    for (name, mut extract) in candidates {
        if e2e {
            end_to_end(name, &mut extract, &pairs, &cam);
            continue;
        }
        let _ = extract(&pairs[0].1); // warm-up, test pairs
        let mut kp = 0usize;
        let mut frames = 0usize;
        let mut t_extract = 0f64;
        let mut t_match = 0f64;
        let mut stats = [[0usize; 3]; 2]; // [dist][pairs, matches, correct]
        for (dist, fa, fb, pa, pb) in &pairs {
            let t0 = Instant::now();
            let a = extract(fa);
            let b = extract(fb);
            t_extract += t0.elapsed().as_secs_f64();
            frames += 2;
            kp += a.xy.len() + b.xy.len();
            let t1 = Instant::now();
            let ratio = std::env::var("RATIO").ok().and_then(|v| v.parse().ok()).unwrap_or(0.8);
            let cap = std::env::var("CAP").ok().and_then(|v| v.parse().ok()).unwrap_or(64);
            let m = mutual(&a, &b, ratio, cap);
            t_match += t1.elapsed().as_secs_f64();
            let d = usize::from(*dist > 0.5);
            stats[d][0] += 1;
            stats[d][1] += m.len();
            stats[d][2] += m.iter().filter(|&&(i, j)| correct(&cam, fa, pa, pb, a.xy[i], b.xy[j])).count();
        }
        println!(
            "{name:32} kp/frame {:6.0}  extract {:6.2} ms/frame  mutual-NN {:5.2} ms/pair | 0.3 m: {:5.0} matches/pair, {:4.1}% right | 1 m: {:5.0} matches/pair, {:4.1}% right",
            kp as f64 / frames as f64,
            1e3 * t_extract / frames as f64,
            1e3 * t_match / pairs.len() as f64,
            stats[0][1] as f64 / stats[0][0] as f64,
            100.0 * stats[0][2] as f64 / stats[0][1].max(1) as f64,
            stats[1][1] as f64 / stats[1][0] as f64,
            100.0 * stats[1][2] as f64 / stats[1][1].max(1) as f64,
        );
    }
}

fn to_rgbd(f: &Frame, cam: &CameraSpec) -> mnav_rgbd::RgbdImage {
    let [cx, cy] = cam.principal_point();
    let k = mnav_rgbd::Intrinsics::new(cam.focal(), cam.focal(), cx - 0.5, cy - 0.5).unwrap();
    mnav_rgbd::RgbdImage::new(mnav_core::ImageSize::new(f.width, f.height), f.rgb.clone(), f.depth.clone(), k).unwrap()
}

fn prepared(feats: Feats, f: &Frame, cam: &CameraSpec) -> mnav_rgbd::PreparedImage {
    let keypoints = feats.xy.iter().map(|p| mnav_rgbd::features::Keypoint { x: p[0], y: p[1], angle: 0.0, octave: 0 }).collect();
    let descriptors = feats.desc.iter().map(|d| mnav_rgbd::features::Descriptor(*d)).collect();
    mnav_rgbd::PreparedImage { image: to_rgbd(f, cam), features: mnav_rgbd::Features::new(keypoints, descriptors).unwrap() }
}

/// The whole mnav-rgbd pipeline (default settings) with this candidate's features.
fn end_to_end(name: &str, extract: &mut dyn FnMut(&Frame) -> Feats, pairs: &[(f32, Frame, Frame, Pose2, Pose2)], cam: &CameraSpec) {
    let matcher = mnav_rgbd::RgbdMatcher::default();
    let mut stats = [[0usize; 4]; 2]; // pairs, matched, matches, within 2 px
    let mut t_pair = 0f64;
    for (dist, fa, fb, pa, pb) in pairs {
        let a = prepared(extract(fa), fa, cam);
        let b = prepared(extract(fb), fb, cam);
        let t = Instant::now();
        let out = matcher.match_pair(&a, &b);
        t_pair += t.elapsed().as_secs_f64();
        let d = usize::from(*dist > 0.5);
        stats[d][0] += 1;
        let m = out.matches();
        if !m.is_empty() {
            stats[d][1] += 1;
        }
        stats[d][2] += m.len();
        stats[d][3] += m.iter().filter(|(p, q)| correct2(cam, fa, pa, pb, [p.x as f32, p.y as f32], [q.x as f32, q.y as f32])).count();
    }
    println!(
        "{name:32} pipeline {:5.2} ms/pair | 0.3 m: {}/{} pairs matched, {} matches, {:.2}% within 2 px | 1 m: {}/{} matched, {} matches, {:.2}% within 2 px",
        1e3 * t_pair / pairs.len() as f64,
        stats[0][1], stats[0][0], stats[0][2], 100.0 * stats[0][3] as f64 / stats[0][2].max(1) as f64,
        stats[1][1], stats[1][0], stats[1][2], 100.0 * stats[1][3] as f64 / stats[1][2].max(1) as f64,
    );
}

fn correct2(cam: &CameraSpec, fa: &Frame, pa: &Pose2, pb: &Pose2, ka: [f32; 2], kb: [f32; 2]) -> bool {
    let f = cam.focal();
    let [cx, cy] = cam.principal_point();
    let z = fa.depth[(ka[1] as u32 * fa.width + ka[0] as u32) as usize];
    let p = [(ka[0] + 0.5 - cx) / f * z, (ka[1] + 0.5 - cy) / f * z, z];
    let q = world_to_camera(pb, cam.mount_height, &camera_to_world(pa, cam.mount_height, &p));
    let (ub, vb) = (f * q[0] / q[2] + cx - 0.5, f * q[1] / q[2] + cy - 0.5);
    q[2] > 0.0 && ((ub - kb[0]).powi(2) + (vb - kb[1]).powi(2)).sqrt() <= 2.0
}

/// A 200-frame map build: frames every 0.15 m along free rows of a medium house, each matched to
/// its next 3 frames (prepare + match timed, rendering not).
fn map_build() {
    let scene = procedural_house(21, HouseSize::Medium);
    let robot = RobotSpec::default();
    let cam = CameraSpec::default();
    let mut poses = vec![];
    'rows: for row in 0..200 {
        let z = 0.5 + row as f32 * 0.3;
        for k in 0..200 {
            let p = Pose2 { x: 0.4 + k as f32 * 0.15, z, yaw: 0.3 * (row as f32).sin() };
            if robot.fits(&scene, p.position()) {
                poses.push(p);
                if poses.len() == 200 {
                    break 'rows;
                }
            }
        }
    }
    let mut renderer = Renderer::new();
    let images: Vec<mnav_rgbd::RgbdImage> = poses
        .iter()
        .map(|p| {
            let mut f = Frame::default();
            renderer.render(&scene, &cam, p, &mut f);
            to_rgbd(&f, &cam)
        })
        .collect();
    let matcher = mnav_rgbd::RgbdMatcher::default();
    let t = Instant::now();
    let prepared: Vec<_> = images.into_iter().map(|i| matcher.prepare(i).unwrap()).collect();
    let t_prepare = t.elapsed().as_secs_f64();
    let (mut pairs, mut matched, mut matches) = (0, 0, 0);
    for i in 0..prepared.len() {
        for j in i + 1..(i + 4).min(prepared.len()) {
            let m = matcher.match_pair(&prepared[i], &prepared[j]);
            pairs += 1;
            matched += usize::from(!m.matches().is_empty());
            matches += m.matches().len();
        }
    }
    let total = t.elapsed().as_secs_f64();
    println!(
        "map build: {} frames, extraction {:.2} s, {pairs} pairs ({matched} matched, {matches} matches) {:.2} s, total {:.2} s",
        prepared.len(),
        t_prepare,
        total - t_prepare,
        total
    );
}
