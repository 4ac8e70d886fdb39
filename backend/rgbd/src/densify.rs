//! Dense matches from a relative pose: each pixel of a grid over the first image is lifted with its
//! depth, moved into the second camera and kept where the second image's own depth there agrees
//! (an occlusion test, like the simulator oracle's but with the estimated pose and no instance
//! ids). The same warp gives ICP its correspondences for refining the pose first.

use mnav_core::Pixel;
use nalgebra::{Isometry3, Matrix6, Point3, Vector3, Vector6};

use crate::image::RgbdImage;
use crate::pose::PointPair;

/// Settings of [`refine_pose`] and [`dense_matches`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DenseOptions {
    /// One pixel in `stride × stride` of the first image is warped (the oracle's sampling).
    pub stride: u32,
    /// The second image's depth must be within `max_depth_error + relative_depth_error · z` of the
    /// warped point's depth `z` (metres): the oracle's 5 cm + 3 %.
    pub max_depth_error: f32,
    pub relative_depth_error: f32,
    /// Where set, the two pixels' colours must also agree to this much in every channel (0–255).
    /// Depth alone accepts a wrong pose that lays one floor onto another; colour does not (on the
    /// simulator's pairs 40 keeps 97–99 % of the right matches and cuts a chance pose's from up to
    /// 235 to at most 25). A camera whose exposure changes between frames may need more or `None`.
    pub max_colour_difference: Option<u8>,
    /// ICP iterations of [`refine_pose`] (it stops earlier once the pose stops moving).
    pub refine_iterations: usize,
    /// Fewer dense matches than this and the pair is refused: the pose explains too little.
    pub min_matches: usize,
    /// More than this share of see-through pixels (the second view sees further than a warped
    /// surface point; occlusion cannot cause that) among those with a depth verdict and the pair
    /// is refused: the pose is wrong.
    pub max_see_through: f32,
    /// Dense matches whose 3-D points lie within this of one plane (metres, the RMS distance to
    /// their best-fitting plane) are refused: any motion within that plane — a floor slid along
    /// its own planks — explains them as well, so they do not fix the pose.
    pub min_thickness: f32,
}

impl Default for DenseOptions {
    fn default() -> Self {
        Self {
            stride: 4,
            max_depth_error: 0.05,
            relative_depth_error: 0.03,
            max_colour_difference: Some(40),
            refine_iterations: 6,
            min_matches: 50,
            max_see_through: 0.2,
            min_thickness: 0.03,
        }
    }
}

/// One grid pixel of the first image that the second image sees too.
#[derive(Debug, Clone, Copy)]
struct Warped {
    first: Pixel,
    second: Pixel,
    first_point: Point3<f32>,
    second_point: Point3<f32>,
}

/// What warping the first image's grid into the second found.
#[derive(Debug, Default)]
struct Warp {
    /// Grid pixels that land on a surface at the predicted depth.
    agreeing: Vec<Warped>,
    /// Grid pixels where the second image sees clearly further than the warped point: it looks
    /// through where the first image saw a surface. Occlusion cannot cause that, a wrong pose does.
    see_through: usize,
}

fn warp(
    first: &RgbdImage,
    second: &RgbdImage,
    second_from_first: &Isometry3<f32>,
    options: &DenseOptions,
) -> Warp {
    let stride = options.stride.max(1);
    let size = first.size();
    let k2 = second.intrinsics();
    let mut out = Warp::default();
    for v in (stride / 2..size.height).step_by(stride as usize) {
        for u in (stride / 2..size.width).step_by(stride as usize) {
            let pa = Pixel::new(u, v);
            let Some(first_point) = first.point_at(pa) else {
                continue;
            };
            let q = second_from_first * first_point;
            let Some(pb) = k2.project(&q).and_then(|uv| second.pixel_near(uv)) else {
                continue;
            };
            let Some(second_point) = second.point_at(pb) else {
                continue;
            };
            let tolerance = options.max_depth_error + options.relative_depth_error * q.z;
            if second_point.z - q.z >= tolerance {
                out.see_through += 1;
                continue;
            }
            if q.z - second_point.z >= tolerance {
                continue; // occluded in the second view
            }
            if let Some(limit) = options.max_colour_difference {
                let (ca, cb) = (first.colour(pa), second.colour(pb));
                if (0..3).any(|c| ca[c].abs_diff(cb[c]) > limit) {
                    continue;
                }
            }
            out.agreeing.push(Warped {
                first: pa,
                second: pb,
                first_point,
                second_point,
            });
        }
    }
    out
}

/// ICP from `initial` (Gauss-Newton): each iteration takes the warp's pixel pairs as
/// correspondences and minimises their point-to-plane distances (along the second image's surface
/// normal) together with the point-to-point distances of `anchors` (the feature inliers). Depth
/// alone cannot tell where along a flat wall the camera is, and point-to-point ICP on projective
/// correspondences would hold on to that slide; the anchors fix it, the dense depth the rest.
/// Without anchors (a pose from tracking) `prior` stands in for them: a guess the pose may leave
/// only as far as the depth insists ([`PRIOR_SIGMA`]), so directions the depth leaves free stay
/// at the guess instead of sliding.
pub fn refine_pose(
    first: &RgbdImage,
    second: &RgbdImage,
    initial: &Isometry3<f32>,
    anchors: &[PointPair],
    prior: Option<&Isometry3<f32>>,
    options: &DenseOptions,
) -> Isometry3<f32> {
    let mut pose = *initial;
    let prior_inverse = prior.map(|p| p.inverse());
    for _ in 0..options.refine_iterations {
        let mut normal_matrix = Matrix6::<f64>::zeros();
        let mut rhs = Vector6::<f64>::zeros();
        // Adds one residual r = jᵀ ξ + r0 with weight w to the normal equations.
        let mut add = |j: Vector6<f64>, r0: f64, w: f64| {
            normal_matrix += w * j * j.transpose();
            rhs -= w * r0 * j;
        };
        let mut count = 0usize;
        for w in warp(first, second, &pose, options).agreeing {
            let Some(n) = surface_normal(second, w.second) else {
                continue;
            };
            // Both views must see the same side of the surface: a thin board seen from its two
            // faces passes the depth test but is not one surface, and would bias the pose.
            let Some(n_first) = surface_normal(first, w.first) else {
                continue;
            };
            if (pose.rotation * n_first).dot(&n) < MIN_NORMAL_COSINE {
                continue;
            }
            let p = (pose * w.first_point).coords.cast::<f64>();
            let n = n.cast::<f64>();
            let r0 = n.dot(&(p - w.second_point.coords.cast::<f64>()));
            // d(n·(p + ω×p + v))/dω = p×n, d/dv = n.
            let pxn = p.cross(&n);
            let j = Vector6::new(pxn.x, pxn.y, pxn.z, n.x, n.y, n.z);
            let sigma = DENSE_SIGMA.0 + DENSE_SIGMA.1 * p.z;
            // Huber: residuals past 2σ (an edge's neighbour, a pixel rounded onto another
            // surface) pull with a constant force rather than one growing with the error.
            let huber = (2.0 * sigma / r0.abs().max(1e-12)).min(1.0);
            add(j, r0, huber / (sigma * sigma));
            count += 1;
        }
        for a in anchors {
            let p = (pose * a.first).coords.cast::<f64>();
            let r = p - a.second.coords.cast::<f64>();
            let sigma = ANCHOR_SIGMA.0 + ANCHOR_SIGMA.1 * p.z;
            for axis in 0..3 {
                // d(p + ω×p + v)/dω = −[p]×, d/dv = I, one row per axis.
                let e = Vector3::<f64>::ith(axis, 1.0);
                let pxe = p.cross(&e);
                let j = Vector6::new(pxe.x, pxe.y, pxe.z, e.x, e.y, e.z);
                add(j, r[axis], 1.0 / (sigma * sigma));
            }
            count += 1;
        }
        if let Some(inverse) = &prior_inverse {
            // The deviation d = log(pose · prior⁻¹) moves by ξ under pose ← exp(ξ) · pose.
            let deviation = pose * inverse;
            let rotation = deviation.rotation.scaled_axis().cast::<f64>();
            let translation = deviation.translation.vector.cast::<f64>();
            for axis in 0..6 {
                let (r0, sigma) = if axis < 3 {
                    (rotation[axis], PRIOR_SIGMA.0)
                } else {
                    (translation[axis - 3], PRIOR_SIGMA.1)
                };
                add(Vector6::<f64>::ith(axis, 1.0), r0, 1.0 / (sigma * sigma));
            }
            count += 1;
        }
        if count < 6 {
            break;
        }
        let Some(step) = normal_matrix.cholesky().map(|c| c.solve(&rhs)) else {
            break;
        };
        let (omega, v) = (
            Vector3::new(step[0], step[1], step[2]).cast::<f32>(),
            Vector3::new(step[3], step[4], step[5]).cast::<f32>(),
        );
        pose = Isometry3::new(v, omega) * pose;
        // Well below a pixel anywhere in a room-sized view.
        if v.norm() < 1e-4 && omega.norm() < 1e-5 {
            break;
        }
    }
    pose
}

/// Standard deviations (metres, `a + b·z`) the refinement weighs residuals by: depth along a
/// normal is good to millimetres, a keypoint's position to about a pixel (≈ 1 % of depth at the
/// simulator's 120° field of view).
const DENSE_SIGMA: (f64, f64) = (0.005, 0.005);
const ANCHOR_SIGMA: (f64, f64) = (0.01, 0.01);
/// The least cosine between the two views' normals of a point ICP pairs (30°).
const MIN_NORMAL_COSINE: f32 = 0.866;
/// How far (radians, metres) a tracked guess is trusted: a few frames of visual odometry.
pub const PRIOR_SIGMA: (f64, f64) = (0.02, 0.03);

/// The unit surface normal at a pixel from its neighbours' points (central differences), where
/// all four have depth close to the pixel's own (no edge runs through it).
fn surface_normal(image: &RgbdImage, p: Pixel) -> Option<Vector3<f32>> {
    let (x, y) = (p.x.checked_sub(1)?, p.y.checked_sub(1)?);
    let centre = image.point_at(p)?;
    let near = |q: Pixel| {
        let point = image.point_at(q)?;
        ((point.z - centre.z).abs() < 0.05 * centre.z).then_some(point)
    };
    let (left, right) = (near(Pixel::new(x, p.y))?, near(Pixel::new(p.x + 1, p.y))?);
    let (up, down) = (near(Pixel::new(p.x, y))?, near(Pixel::new(p.x, p.y + 1))?);
    let n = (right - left).cross(&(down - up));
    let norm = n.norm();
    (norm > 1e-12).then(|| n / norm)
}

/// Dense matches of a pair under one pose.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DenseMatches {
    /// Pixel pairs (first → second) of the grid pixels the second image sees at the depth the
    /// pose predicts.
    pub matches: Vec<(Pixel, Pixel)>,
    /// Grid pixels where the second image sees through the warped surface (see [`DenseOptions`]).
    pub see_through: usize,
    /// RMS distance (metres) of the matches' points (first camera frame) to their best-fitting
    /// plane; 0 for fewer than three.
    pub thickness: f32,
}

impl DenseMatches {
    /// The share of grid pixels with a depth verdict that contradict the pose.
    pub fn see_through_share(&self) -> f32 {
        self.see_through as f32 / (self.see_through + self.matches.len()).max(1) as f32
    }
}

/// The grid pixels of `first` that `second` sees where the pose puts them.
pub fn dense_matches(
    first: &RgbdImage,
    second: &RgbdImage,
    second_from_first: &Isometry3<f32>,
    options: &DenseOptions,
) -> DenseMatches {
    let w = warp(first, second, second_from_first, options);
    let points: Vec<Point3<f32>> = w
        .agreeing
        .iter()
        .filter_map(|m| first.point_at(m.first))
        .collect();
    DenseMatches {
        matches: w.agreeing.iter().map(|w| (w.first, w.second)).collect(),
        see_through: w.see_through,
        thickness: thickness(&points),
    }
}

/// RMS distance of `points` to their least-squares plane: the square root of the smallest
/// eigenvalue of their covariance.
pub fn thickness(points: &[Point3<f32>]) -> f32 {
    if points.len() < 3 {
        return 0.0;
    }
    let n = points.len() as f64;
    let mean = points
        .iter()
        .fold(Vector3::<f64>::zeros(), |s, p| s + p.coords.cast::<f64>())
        / n;
    let covariance = points.iter().fold(nalgebra::Matrix3::<f64>::zeros(), |s, p| {
        let d = p.coords.cast::<f64>() - mean;
        s + d * d.transpose()
    }) / n;
    let smallest = nalgebra::SymmetricEigen::new(covariance).eigenvalues.min();
    smallest.max(0.0).sqrt() as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thickness_is_the_rms_distance_to_the_best_plane() {
        // A tilted plane (any orientation): no thickness.
        let plane: Vec<Point3<f32>> = (0..100)
            .map(|k| {
                let (a, b) = ((k % 10) as f32 * 0.1, (k / 10) as f32 * 0.1);
                Point3::new(a, 0.3 * a + 0.5 * b + 1.0, b + 2.0)
            })
            .collect();
        assert!(thickness(&plane) < 1e-4, "{}", thickness(&plane));
        // Two parallel planes 0.2 m apart, half the points on each: 0.1 m RMS off the middle one.
        let slab: Vec<Point3<f32>> = (0..200)
            .map(|k| {
                let (a, b) = ((k % 10) as f32 * 0.3, ((k / 10) % 10) as f32 * 0.3);
                Point3::new(a, if k < 100 { 0.0 } else { 0.2 }, b)
            })
            .collect();
        assert!((thickness(&slab) - 0.1).abs() < 1e-4, "{}", thickness(&slab));
        assert_eq!(thickness(&plane[..2]), 0.0);
    }
    use crate::image::Intrinsics;
    use mnav_core::ImageSize;

    /// A camera looking at a tilted plane with a step in it, and the same scene from a moved camera.
    fn pair(moved: &Isometry3<f32>) -> (RgbdImage, RgbdImage) {
        let (w, h) = (64u32, 48u32);
        let k = Intrinsics::new(50.0, 50.0, 31.5, 23.5).unwrap();
        // Scene surface in world (= first camera) frame: z = 3 + 0.02 x_px-ish, depth by ray-casting a plane.
        let render = |camera_from_world: &Isometry3<f32>| {
            let world_from_camera = camera_from_world.inverse();
            let mut depth = Vec::new();
            let mut rgb = Vec::new();
            for v in 0..h {
                for u in 0..w {
                    let dir = Vector3::new((u as f32 - k.cx) / k.fx, (v as f32 - k.cy) / k.fy, 1.0);
                    // Plane n·X = 3 with n tilted (world frame), in camera coordinates.
                    let n = Vector3::new(0.2, 0.1, 1.0);
                    let origin = world_from_camera.translation.vector;
                    let d_world = world_from_camera.rotation * dir;
                    let t = (3.0 - n.dot(&origin)) / n.dot(&d_world);
                    depth.push(t);
                    let x = origin + d_world * t;
                    let g = (128.0 + 100.0 * (x.x * 7.0).sin() * (x.y * 5.0).cos()) as u8;
                    rgb.extend_from_slice(&[g, g, g]);
                }
            }
            RgbdImage::new(ImageSize::new(w, h), rgb, depth, k).unwrap()
        };
        (render(&Isometry3::identity()), render(moved))
    }

    #[test]
    fn the_true_pose_matches_grid_pixels_to_where_they_project() {
        let moved = Isometry3::new(Vector3::new(0.1, 0.0, -0.2), Vector3::new(0.0, 0.05, 0.0));
        let (a, b) = pair(&moved);
        let dense = dense_matches(&a, &b, &moved, &DenseOptions::default());
        assert_eq!(dense.see_through, 0);
        let matches = dense.matches;
        assert!(matches.len() > 120, "{} matches", matches.len());
        for (pa, pb) in &matches {
            let q = moved * a.point_at(*pa).unwrap();
            let [u, v] = b.intrinsics().project(&q).unwrap();
            assert!((u - pb.x as f32).abs() <= 0.5 + 1e-3 && (v - pb.y as f32).abs() <= 0.5 + 1e-3);
        }
        // A pose 0.5 m off along the view: the depth test fails nearly everywhere. Too far
        // forward the warped points land in front of the second view's surface (it sees through
        // them); too far back behind it, which looks like occlusion and proves nothing.
        for (z, see_through) in [(-0.7, true), (0.3, false)] {
            let wrong = Isometry3::new(Vector3::new(0.1, 0.0, z), Vector3::new(0.0, 0.05, 0.0));
            let dense = dense_matches(&a, &b, &wrong, &DenseOptions::default());
            assert!(dense.matches.len() < 10, "{dense:?}");
            assert_eq!(dense.see_through_share() > 0.9, see_through, "{dense:?}");
        }
    }

    #[test]
    fn colour_disagreement_drops_matches_when_asked() {
        let moved = Isometry3::new(Vector3::new(0.1, 0.0, -0.2), Vector3::new(0.0, 0.05, 0.0));
        let (a, b) = pair(&moved);
        let inverted: Vec<u8> = b.rgb().iter().map(|c| 255 - c).collect();
        let b = RgbdImage::new(b.size(), inverted, b.depth().to_vec(), *b.intrinsics()).unwrap();
        let depth_only = DenseOptions {
            max_colour_difference: None,
            ..DenseOptions::default()
        };
        let all = dense_matches(&a, &b, &moved, &depth_only).matches.len();
        let coloured = dense_matches(&a, &b, &moved, &DenseOptions::default())
            .matches
            .len();
        assert!(all > 120 && coloured < all / 2, "{coloured} of {all}");
    }

    #[test]
    fn refinement_moves_a_nearby_pose_to_the_truth() {
        let moved = Isometry3::new(Vector3::new(0.1, 0.02, -0.2), Vector3::new(0.01, 0.05, 0.0));
        let (a, b) = pair(&moved);
        let start = Isometry3::new(Vector3::new(0.12, 0.01, -0.18), Vector3::new(0.0, 0.06, 0.0));
        // Anchors: a few exact pairs, as feature inliers would be.
        let anchors: Vec<PointPair> = [(10, 10), (50, 12), (30, 40), (8, 36), (56, 30)]
            .iter()
            .map(|&(u, v)| {
                let p = a.point_at(Pixel::new(u, v)).unwrap();
                PointPair {
                    first: p,
                    second: moved * p,
                }
            })
            .collect();
        let refined = refine_pose(&a, &b, &start, &anchors, None, &DenseOptions::default());
        let error = refined.inverse() * moved;
        assert!(error.translation.vector.norm() < 0.01, "{refined:?}");
        assert!(error.rotation.angle() < 0.005, "{refined:?}");
    }
}
