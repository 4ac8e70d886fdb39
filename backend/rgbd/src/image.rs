//! An RGB-D image: colour, metric depth and the pinhole intrinsics that turn one into 3-D points.

use mnav_core::{ImageSize, Pixel, Pointmap};
use nalgebra::Point3;

use crate::RgbdError;

/// Pinhole intrinsics in pixels, in the OpenCV / ROS `camera_info` convention: the centre of pixel
/// `(u, v)` (column, row) is at image coordinates `(u, v)`, so a camera-frame point `(x, y, z)`
/// (x right, y down, z forward) projects to `(fx·x/z + cx, fy·y/z + cy)`.
///
/// The simulator puts pixel centres at `u + 0.5` with its principal point at `width / 2`; in this
/// convention that camera has `cx = width / 2 − 0.5`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// Checked intrinsics: positive finite focal lengths, finite principal point.
    pub fn new(fx: f32, fy: f32, cx: f32, cy: f32) -> Result<Self, RgbdError> {
        let ok = fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite();
        if !ok {
            return Err(RgbdError::Intrinsics { fx, fy, cx, cy });
        }
        Ok(Self { fx, fy, cx, cy })
    }

    /// The camera-frame point seen at image coordinates `(u, v)` at depth `z` (along the optical axis).
    #[inline]
    pub fn unproject(&self, u: f32, v: f32, z: f32) -> Point3<f32> {
        Point3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z)
    }

    /// Image coordinates of a camera-frame point; `None` behind (or nearly at) the camera.
    #[inline]
    pub fn project(&self, p: &Point3<f32>) -> Option<[f32; 2]> {
        // 1 cm: nearer than any depth camera measures, and keeps the division tame.
        (p.z > 0.01).then(|| [self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }
}

/// Whether a depth reading is a measurement: finite and in front of the camera. Depth cameras
/// report "no reading" as 0 (ROS 16UC1), NaN (REP 118 32FC1) or ±inf (ray-cast misses).
#[inline]
pub fn is_valid_depth(z: f32) -> bool {
    z.is_finite() && z > 0.0
}

/// One RGB-D frame: RGB8 colour and metric depth (metres along the optical axis), row-major and
/// registered to each other, with the colour camera's intrinsics.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdImage {
    size: ImageSize,
    rgb: Vec<u8>,
    depth: Vec<f32>,
    intrinsics: Intrinsics,
}

impl RgbdImage {
    /// Wraps row-major buffers: `rgb` holds 3 bytes per pixel, `depth` one value per pixel.
    pub fn new(
        size: ImageSize,
        rgb: Vec<u8>,
        depth: Vec<f32>,
        intrinsics: Intrinsics,
    ) -> Result<Self, RgbdError> {
        let pixels = size.pixel_count();
        let check = |what, expected: usize, found: usize| {
            if expected == found {
                Ok(())
            } else {
                Err(RgbdError::BufferSize {
                    width: size.width,
                    height: size.height,
                    what,
                    expected,
                    found,
                })
            }
        };
        check("RGB", 3 * pixels, rgb.len())?;
        check("depth", pixels, depth.len())?;
        let intrinsics = Intrinsics::new(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)?;
        Ok(Self {
            size,
            rgb,
            depth,
            intrinsics,
        })
    }

    pub fn size(&self) -> ImageSize {
        self.size
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    pub fn rgb(&self) -> &[u8] {
        &self.rgb
    }

    pub fn depth(&self) -> &[f32] {
        &self.depth
    }

    /// The colour of a pixel inside the image.
    #[inline]
    pub fn colour(&self, p: Pixel) -> [u8; 3] {
        let i = 3 * self.size.index(p) as usize;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// The measured depth at a pixel, if it is inside and valid.
    #[inline]
    pub fn depth_at(&self, p: Pixel) -> Option<f32> {
        if !self.size.contains(p) {
            return None;
        }
        let z = self.depth[self.size.index(p) as usize];
        is_valid_depth(z).then_some(z)
    }

    /// The camera-frame point at a pixel, if its depth is valid.
    #[inline]
    pub fn point_at(&self, p: Pixel) -> Option<Point3<f32>> {
        let z = self.depth_at(p)?;
        Some(self.intrinsics.unproject(p.x as f32, p.y as f32, z))
    }

    /// The pixel nearest to image coordinates `(u, v)`, if inside the image.
    #[inline]
    pub fn pixel_near(&self, [u, v]: [f32; 2]) -> Option<Pixel> {
        let (u, v) = (u.round(), v.round());
        // The negated comparisons also reject NaN.
        if !(u >= 0.0 && v >= 0.0 && u < self.size.width as f32 && v < self.size.height as f32) {
            return None;
        }
        Some(Pixel::new(u as u32, v as u32))
    }

    /// The image's pointmap in its own camera frame, straight from depth and intrinsics; pixels
    /// without valid depth hold NaN, as the simulator's and MASt3R's pointmaps mark them.
    pub fn pointmap(&self) -> Pointmap {
        let w = self.size.width.max(1);
        let points = self
            .depth
            .iter()
            .enumerate()
            .map(|(i, &z)| {
                if !is_valid_depth(z) {
                    return [f32::NAN; 3];
                }
                let (u, v) = ((i as u32 % w) as f32, (i as u32 / w) as f32);
                let p = self.intrinsics.unproject(u, v, z);
                [p.x, p.y, p.z]
            })
            .collect();
        // The buffer sizes were checked in `new`, so this cannot fail.
        Pointmap::new(self.size, points).unwrap_or_else(|_| Pointmap::invalid(self.size))
    }

    /// Luma (ITU-R BT.601 weights in 8-bit fixed point), what the feature detector sees.
    pub fn gray(&self) -> Vec<u8> {
        self.rgb
            .chunks_exact(3)
            .map(|p| ((77 * u32::from(p[0]) + 150 * u32::from(p[1]) + 29 * u32::from(p[2]) + 128) >> 8) as u8)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intrinsics() -> Intrinsics {
        Intrinsics::new(100.0, 110.0, 1.5, 0.5).unwrap()
    }

    #[test]
    fn pointmap_is_the_pinhole_model_and_marks_invalid_depth() {
        let size = ImageSize::new(4, 2);
        let depth = vec![
            1.0,
            0.0,
            f32::NAN,
            f32::INFINITY,
            -2.0,
            2.5,
            f32::NEG_INFINITY,
            0.25,
        ];
        let image = RgbdImage::new(size, vec![0; 24], depth, intrinsics()).unwrap();
        let pm = image.pointmap();
        let p = pm.points();
        assert_eq!(p[0], [(0.0 - 1.5) / 100.0, (0.0 - 0.5) / 110.0, 1.0]);
        assert_eq!(p[5], [(1.0 - 1.5) / 100.0 * 2.5, (1.0 - 0.5) / 110.0 * 2.5, 2.5]);
        assert_eq!(
            p[7],
            [(3.0 - 1.5) / 100.0 * 0.25, (1.0 - 0.5) / 110.0 * 0.25, 0.25]
        );
        for i in [1, 2, 3, 4, 6] {
            assert!(p[i].iter().all(|c| c.is_nan()), "pixel {i}: {:?}", p[i]);
            assert!(pm.valid_at(i as u32).is_none());
            assert!(image.point_at(size.pixel(i as u32)).is_none());
        }
        assert_eq!(
            image.point_at(Pixel::new(1, 1)).map(|q| [q.x, q.y, q.z]),
            Some(p[5])
        );
        assert!(image.point_at(Pixel::new(4, 0)).is_none());
    }

    #[test]
    fn projection_inverts_unprojection() {
        let k = intrinsics();
        let p = k.unproject(37.25, -4.5, 3.0);
        let [u, v] = k.project(&p).unwrap();
        assert!((u - 37.25).abs() < 1e-4 && (v + 4.5).abs() < 1e-4);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn malformed_images_are_refused() {
        let size = ImageSize::new(3, 2);
        assert!(matches!(
            RgbdImage::new(size, vec![0; 17], vec![1.0; 6], intrinsics()),
            Err(RgbdError::BufferSize { what: "RGB", .. })
        ));
        assert!(matches!(
            RgbdImage::new(size, vec![0; 18], vec![1.0; 5], intrinsics()),
            Err(RgbdError::BufferSize { what: "depth", .. })
        ));
        let bad = Intrinsics {
            fx: 0.0,
            ..intrinsics()
        };
        assert!(matches!(
            RgbdImage::new(size, vec![0; 18], vec![1.0; 6], bad),
            Err(RgbdError::Intrinsics { .. })
        ));
        assert!(Intrinsics::new(1.0, 1.0, f32::NAN, 0.0).is_err());
    }

    #[test]
    fn pixels_near_coordinates_stay_inside() {
        let image = RgbdImage::new(ImageSize::new(3, 2), vec![0; 18], vec![1.0; 6], intrinsics()).unwrap();
        assert_eq!(image.pixel_near([2.4, 1.49]), Some(Pixel::new(2, 1)));
        assert_eq!(image.pixel_near([-0.4, 0.0]), Some(Pixel::new(0, 0)));
        assert_eq!(image.pixel_near([2.6, 0.0]), None);
        assert_eq!(image.pixel_near([0.0, f32::NAN]), None);
    }
}
