//! The oracle matcher: correspondences and pointmaps from true geometry, optionally degraded to look
//! like MASt3R's.
//!
//! A pixel of view A is lifted to the world with A's depth, projected into view B, and kept when B
//! sees the same surface there (same instance, depth within 3 % + 5 cm): an exact, occlusion-aware
//! match. The `mast3r-like` preset then applies what MASt3R gets wrong (a per-frame metric scale
//! error, per-pixel depth noise, dropped matches, outlier matches) and a confidence map, all
//! seeded so a run is reproducible.

use std::str::FromStr;

use mnav_core::rng::SplitMix64;
use mnav_core::{Pixel, Pointmap};

use crate::render::{CameraSpec, Frame, Pose2, camera_to_world, world_to_camera};

/// One rendered view with where it was taken from.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub frame: &'a Frame,
    pub pose: Pose2,
    pub camera: CameraSpec,
}

/// Exact correspondences from `a` to `b`, sampling `a` on a grid of `stride` pixels.
pub fn oracle_matches(a: &View, b: &View, stride: u32) -> Vec<(Pixel, Pixel)> {
    let stride = stride.max(1);
    let (fa, fb) = (a.camera.focal(), b.camera.focal());
    let [cxa, cya] = a.camera.principal_point();
    let [cxb, cyb] = b.camera.principal_point();
    let (wb, hb) = (b.frame.width, b.frame.height);
    let mut out = Vec::new();
    for v in (stride / 2..a.frame.height).step_by(stride as usize) {
        for u in (stride / 2..a.frame.width).step_by(stride as usize) {
            let i = (v * a.frame.width + u) as usize;
            let z = a.frame.depth[i];
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            let p = [
                (u as f32 + 0.5 - cxa) / fa * z,
                (v as f32 + 0.5 - cya) / fa * z,
                z,
            ];
            let world = camera_to_world(&a.pose, a.frame.eye, &p);
            let q = world_to_camera(&b.pose, b.frame.eye, &world);
            if q[2] < 0.05 {
                continue;
            }
            let ub = (fb * q[0] / q[2] + cxb - 0.5).round();
            let vb = (fb * q[1] / q[2] + cyb - 0.5).round();
            if ub < 0.0 || vb < 0.0 || ub >= wb as f32 || vb >= hb as f32 {
                continue;
            }
            let j = (vb as u32 * wb + ub as u32) as usize;
            let same_surface = b.frame.instance[j] == a.frame.instance[i];
            if same_surface && (b.frame.depth[j] - q[2]).abs() < 0.05 + 0.03 * q[2] {
                out.push((Pixel::new(u, v), Pixel::new(ub as u32, vb as u32)));
            }
        }
    }
    out
}

/// How far the oracle's output is degraded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NoisePreset {
    /// Exact geometry.
    #[default]
    None,
    /// Roughly MASt3R's errors: ±3 % metric scale per frame, 1 % depth noise, 20 % of matches
    /// dropped, 5 % replaced by outliers, confidence falling with depth.
    Mast3rLike,
}

impl NoisePreset {
    pub fn name(&self) -> &'static str {
        match self {
            NoisePreset::None => "none",
            NoisePreset::Mast3rLike => "mast3r-like",
        }
    }
}

impl FromStr for NoisePreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(NoisePreset::None),
            "mast3r-like" => Ok(NoisePreset::Mast3rLike),
            _ => Err(format!(
                "unknown noise preset {s:?} (expected none or mast3r-like)"
            )),
        }
    }
}

impl std::fmt::Display for NoisePreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The preset applied with a seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NoiseModel {
    pub preset: NoisePreset,
    pub seed: u64,
}

impl NoiseModel {
    fn rng(&self, stream: u64, index: u64) -> SplitMix64 {
        SplitMix64::new(
            self.seed
                ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03),
        )
    }

    /// The pointmap and confidence (≥ 1, MASt3R's convention) the matcher reports for frame `index`.
    pub fn pointmap(&self, frame: &Frame, camera: &CameraSpec, index: u64) -> (Pointmap, Vec<f32>) {
        let mut pointmap = frame.pointmap(camera);
        let confidence: Vec<f32> = pointmap
            .points()
            .iter()
            .map(|p| {
                if p[2].is_finite() {
                    1.0 + 9.0 * (-p[2] / 6.0).exp()
                } else {
                    1.0
                }
            })
            .collect();
        if self.preset == NoisePreset::Mast3rLike {
            let mut rng = self.rng(1, index);
            let scale = 1.0 + 0.03 * gaussian(&mut rng);
            for p in pointmap.points_mut() {
                let noise = 1.0 + 0.01 * gaussian(&mut rng);
                for c in p.iter_mut() {
                    *c *= scale * noise;
                }
            }
        }
        (pointmap, confidence)
    }

    /// The matches the matcher reports for pair `index`, from the exact ones.
    pub fn matches(
        &self,
        exact: Vec<(Pixel, Pixel)>,
        width: u32,
        height: u32,
        index: u64,
    ) -> Vec<(Pixel, Pixel)> {
        if self.preset == NoisePreset::None {
            return exact;
        }
        let mut rng = self.rng(2, index);
        let mut out = Vec::with_capacity(exact.len());
        for (a, b) in exact {
            if rng.unit() < 0.2 {
                continue; // dropped
            }
            if rng.unit() < 0.05 {
                out.push((
                    a,
                    Pixel::new(
                        rng.below(width as usize) as u32,
                        rng.below(height as usize) as u32,
                    ),
                ));
            } else {
                out.push((a, b));
            }
        }
        out
    }
}

/// A standard normal sample (Box–Muller).
fn gaussian(rng: &mut SplitMix64) -> f32 {
    let u1 = rng.unit().max(1e-7);
    let u2 = rng.unit();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::{HouseSize, procedural_house};
    use crate::render::Renderer;
    use crate::robot::RobotSpec;

    #[test]
    fn oracle_matches_reproject_within_a_pixel() {
        let scene = procedural_house(4, HouseSize::Small);
        let robot = RobotSpec::default();
        let teach = CameraSpec {
            mount_height: 1.31,
            ..CameraSpec::default()
        };
        let repeat = CameraSpec::default();
        let start = (0..400)
            .map(|i| Pose2 {
                x: 0.5 + (i % 20) as f32 * 0.35,
                z: 0.5 + (i / 20) as f32 * 0.45,
                yaw: 0.8,
            })
            .find(|p| robot.fits(&scene, p.position()) && robot.fits(&scene, [p.x + 0.3, p.z + 0.1]))
            .unwrap();
        let moved = Pose2 {
            x: start.x + 0.3,
            z: start.z + 0.1,
            yaw: start.yaw - 0.15,
        };
        let mut renderer = Renderer::new();
        let (mut fa, mut fb) = (Frame::default(), Frame::default());
        renderer.render(&scene, &teach, &start, &mut fa);
        renderer.render(&scene, &repeat, &moved, &mut fb);
        let a = View {
            frame: &fa,
            pose: start,
            camera: teach,
        };
        let b = View {
            frame: &fb,
            pose: moved,
            camera: repeat,
        };
        let matches = oracle_matches(&a, &b, 4);
        assert!(matches.len() > 500, "only {} matches", matches.len());
        let f = repeat.focal();
        let [cx, cy] = repeat.principal_point();
        for (pa, pb) in &matches {
            let z = fa.depth[(pa.y * fa.width + pa.x) as usize];
            let p = [
                (pa.x as f32 + 0.5 - 160.0) / teach.focal() * z,
                (pa.y as f32 + 0.5 - 120.0) / teach.focal() * z,
                z,
            ];
            let q = world_to_camera(
                &moved,
                repeat.mount_height,
                &camera_to_world(&start, teach.mount_height, &p),
            );
            let (u, v) = (f * q[0] / q[2] + cx - 0.5, f * q[1] / q[2] + cy - 0.5);
            assert!((u - pb.x as f32).abs() <= 0.5 + 1e-3 && (v - pb.y as f32).abs() <= 0.5 + 1e-3);
            // Same surface seen in both.
            assert_eq!(
                fa.instance[(pa.y * fa.width + pa.x) as usize],
                fb.instance[(pb.y * fb.width + pb.x) as usize]
            );
        }
    }

    /// A small house, a 64×48 camera and the first free pose of a coarse scan, facing yaw 2.
    fn small_scene_camera_and_free_pose() -> (crate::scene::Scene, CameraSpec, Pose2) {
        let scene = procedural_house(6, HouseSize::Small);
        let cam = CameraSpec {
            width: 64,
            height: 48,
            ..CameraSpec::default()
        };
        let pose = (0..400)
            .map(|i| Pose2 {
                x: 0.5 + (i % 20) as f32 * 0.35,
                z: 0.5 + (i / 20) as f32 * 0.45,
                yaw: 2.0,
            })
            .find(|p| RobotSpec::default().fits(&scene, p.position()))
            .unwrap();
        (scene, cam, pose)
    }

    #[test]
    fn the_oracle_is_a_matcher() {
        use mnav_core::Matcher;
        let (scene, cam, pose) = small_scene_camera_and_free_pose();
        let moved = Pose2 {
            yaw: pose.yaw + 0.1,
            ..pose
        };
        let mut renderer = Renderer::new();
        let (mut a, mut b) = (Frame::default(), Frame::default());
        renderer.render(&scene, &cam, &pose, &mut a);
        renderer.render(&scene, &cam, &moved, &mut b);
        let matcher = OracleMatcher::new(
            NoiseModel {
                preset: NoisePreset::None,
                seed: 0,
            },
            4,
        );
        let va = IndexedView {
            view: View {
                frame: &a,
                pose,
                camera: cam,
            },
            index: 0,
        };
        let vb = IndexedView {
            view: View {
                frame: &b,
                pose: moved,
                camera: cam,
            },
            index: 1,
        };
        let geometry = matcher.geometry(&va).unwrap();
        assert_eq!(geometry.pointmap, a.pointmap(&cam));
        assert_eq!(geometry.confidence.len(), 64 * 48);
        let pair = matcher.correspondences(&va, &vb).unwrap();
        assert_eq!(pair.matches, oracle_matches(&va.view, &vb.view, 4));
        assert!(!pair.matches.is_empty());
    }

    #[test]
    fn noise_presets_are_seeded() {
        let (scene, cam, pose) = small_scene_camera_and_free_pose();
        let mut frame = Frame::default();
        Renderer::new().render(&scene, &cam, &pose, &mut frame);
        let exact = NoiseModel {
            preset: NoisePreset::None,
            seed: 1,
        };
        let noisy = NoiseModel {
            preset: NoisePreset::Mast3rLike,
            seed: 1,
        };
        let (pm_exact, conf) = exact.pointmap(&frame, &cam, 3);
        assert_eq!(pm_exact, frame.pointmap(&cam));
        assert!(conf.iter().all(|&c| c >= 1.0));
        let (a, _) = noisy.pointmap(&frame, &cam, 3);
        assert_eq!(a, noisy.pointmap(&frame, &cam, 3).0);
        assert_ne!(a, pm_exact);
        let view = View {
            frame: &frame,
            pose,
            camera: cam,
        };
        let m = oracle_matches(&view, &view, 2);
        let kept = noisy.matches(m.clone(), 64, 48, 0);
        assert!(kept.len() < m.len() && kept.len() > m.len() / 2);
        assert_eq!(kept, noisy.matches(m.clone(), 64, 48, 0));
        assert_eq!(exact.matches(m.clone(), 64, 48, 0), m);
        assert_eq!("mast3r-like".parse::<NoisePreset>(), Ok(NoisePreset::Mast3rLike));
        assert!(
            "gaussian"
                .parse::<NoisePreset>()
                .unwrap_err()
                .contains("gaussian")
        );
    }
}

/// The oracle as a [`mnav_core::Matcher`]: images are rendered views (borrowed for `'a`) with
/// their poses.
#[derive(Debug, Clone, Copy)]
pub struct OracleMatcher<'a> {
    pub noise: NoiseModel,
    /// One pixel in `stride × stride` is sampled for correspondences.
    pub stride: u32,
    views: std::marker::PhantomData<&'a ()>,
}

impl OracleMatcher<'_> {
    pub fn new(noise: NoiseModel, stride: u32) -> Self {
        Self {
            noise,
            stride,
            views: std::marker::PhantomData,
        }
    }
}

/// A view with the index the noise model seeds itself with.
#[derive(Debug, Clone, Copy)]
pub struct IndexedView<'a> {
    pub view: View<'a>,
    pub index: u64,
}

impl<'a> mnav_core::Matcher for OracleMatcher<'a> {
    type Image = IndexedView<'a>;
    type Error = std::convert::Infallible;

    fn geometry(&self, image: &Self::Image) -> Result<mnav_core::ImageGeometry, Self::Error> {
        let (pointmap, confidence) = self
            .noise
            .pointmap(image.view.frame, &image.view.camera, image.index);
        Ok(mnav_core::ImageGeometry { pointmap, confidence })
    }

    fn correspondences(
        &self,
        first: &Self::Image,
        second: &Self::Image,
    ) -> Result<mnav_core::PairCorrespondences, Self::Error> {
        let exact = oracle_matches(&first.view, &second.view, self.stride);
        let (w, h) = (second.view.frame.width, second.view.frame.height);
        let pair_index = first.index.wrapping_mul(1_000_003).wrapping_add(second.index);
        Ok(mnav_core::PairCorrespondences {
            matches: self.noise.matches(exact, w, h, pair_index),
        })
    }
}
