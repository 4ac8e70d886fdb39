//! A metric depth image: distance along the camera's optical axis (z) per pixel, in metres, as
//! RGB-D cameras and REP 118 give it. Invalid pixels (no return, too close, out of range) are NaN.
//!
//! Cameras and files carry depth as 16-bit millimetres (0 = invalid: OpenNI, RealSense, TUM
//! RGB-D's PNGs); [`DepthImage::from_millimetres`] and [`DepthImage::to_millimetres`] convert.

use crate::geometry::{ImageSize, Pixel};

/// The farthest depth 16-bit millimetres hold.
pub const MAX_MILLIMETRE_DEPTH: f32 = u16::MAX as f32 / 1000.0;

/// Why a depth image cannot be made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("a {width}x{height} depth image needs {expected} values, got {got}")]
pub struct DepthSizeError {
    pub width: u32,
    pub height: u32,
    pub expected: usize,
    pub got: usize,
}

/// Metric depth per pixel, row-major; NaN where the camera measured nothing.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    size: ImageSize,
    metres: Vec<f32>,
}

impl DepthImage {
    /// Depth from metres; zero, negative and non-finite values become invalid (NaN), as
    /// `depth_image_proc` treats float depth.
    pub fn from_metres(size: ImageSize, mut metres: Vec<f32>) -> Result<Self, DepthSizeError> {
        check_len(size, metres.len())?;
        for z in &mut metres {
            if !(z.is_finite() && *z > 0.0) {
                *z = f32::NAN;
            }
        }
        Ok(Self { size, metres })
    }

    /// Depth from 16-bit millimetres, 0 invalid.
    pub fn from_millimetres(size: ImageSize, millimetres: &[u16]) -> Result<Self, DepthSizeError> {
        check_len(size, millimetres.len())?;
        let metres = millimetres
            .iter()
            .map(|&mm| if mm == 0 { f32::NAN } else { f32::from(mm) / 1000.0 })
            .collect();
        Ok(Self { size, metres })
    }

    /// 16-bit millimetres, rounded; invalid pixels and depths beyond
    /// [`MAX_MILLIMETRE_DEPTH`] become 0 (invalid), as drivers publish out-of-range returns.
    pub fn to_millimetres(&self) -> Vec<u16> {
        self.metres
            .iter()
            .map(|&z| {
                let mm = (z * 1000.0).round();
                if mm.is_finite() && mm >= 1.0 && mm <= f32::from(u16::MAX) {
                    mm as u16
                } else {
                    0
                }
            })
            .collect()
    }

    pub fn size(&self) -> ImageSize {
        self.size
    }

    /// The depths, row-major, NaN where invalid.
    pub fn metres(&self) -> &[f32] {
        &self.metres
    }

    /// The depth at a pixel, `None` outside the image or where invalid.
    pub fn at(&self, p: Pixel) -> Option<f32> {
        if !self.size.contains(p) {
            return None;
        }
        let z = self.metres[self.size.index(p) as usize];
        z.is_finite().then_some(z)
    }

    /// How many pixels have a depth.
    pub fn valid_count(&self) -> usize {
        self.metres.iter().filter(|z| z.is_finite()).count()
    }
}

fn check_len(size: ImageSize, got: usize) -> Result<(), DepthSizeError> {
    let expected = size.pixel_count();
    if got != expected {
        return Err(DepthSizeError {
            width: size.width,
            height: size.height,
            expected,
            got,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn invalid_metres_become_nan() {
        let size = ImageSize::new(3, 2);
        let d = DepthImage::from_metres(size, vec![1.5, 0.0, -1.0, f32::NAN, f32::INFINITY, 2.0]).unwrap();
        assert_eq!(d.valid_count(), 2);
        assert_eq!(d.at(Pixel::new(0, 0)), Some(1.5));
        assert_eq!(d.at(Pixel::new(1, 0)), None);
        assert_eq!(d.at(Pixel::new(2, 1)), Some(2.0));
        assert_eq!(d.at(Pixel::new(3, 0)), None, "outside");
    }

    #[test]
    fn wrong_sizes_are_refused() {
        let e = DepthImage::from_millimetres(ImageSize::new(4, 4), &[1; 15]).unwrap_err();
        assert_eq!(e.expected, 16);
        assert!(e.to_string().contains("4x4"), "{e}");
    }

    #[test]
    fn far_and_invalid_depths_become_zero_millimetres() {
        let size = ImageSize::new(4, 1);
        let d = DepthImage::from_metres(size, vec![0.0, 65.535, 65.6, 0.0004]).unwrap();
        assert_eq!(d.to_millimetres(), vec![0, 65535, 0, 0]);
    }

    proptest! {
        #[test]
        fn millimetres_round_trip_exactly(mm in proptest::collection::vec(any::<u16>(), 12)) {
            let d = DepthImage::from_millimetres(ImageSize::new(4, 3), &mm).unwrap();
            prop_assert_eq!(d.to_millimetres(), mm.clone());
            prop_assert_eq!(d.valid_count(), mm.iter().filter(|&&m| m != 0).count());
        }

        #[test]
        fn metres_round_to_the_nearest_millimetre(mm in 1u32..65_535_000) {
            // Depths drawn as integers in micrometres (proptest's f32 ranges can trip an assertion).
            let z = mm as f32 * 1e-6;
            let d = DepthImage::from_metres(ImageSize::new(1, 1), vec![z]).unwrap();
            let back = d.to_millimetres()[0];
            if z * 1000.0 >= 0.5 {
                prop_assert!((f32::from(back) * 1e-3 - z).abs() <= 0.0005 + z * 1e-6, "{z} -> {back}");
            } else {
                prop_assert_eq!(back, 0);
            }
        }
    }
}
