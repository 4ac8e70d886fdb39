//! The optional `frames/NNNNNN.png` images of a teach bundle, and beside them, for an RGB-D
//! camera, `depth/NNNNNN.png`: 16-bit grey PNGs in millimetres, 0 invalid (the lossless layout
//! of TUM RGB-D and OpenNI recordings, at a scale of 1000 per metre).

use std::path::Path;

use image::ImageEncoder;
use mnav_core::{DepthImage, ImageSize};

use crate::BundleError;
use crate::atomic::write_atomically;

/// Folder of a bundle's RGB images.
pub const FRAMES_FOLDER: &str = "frames";

/// Folder of a bundle's depth images.
pub const DEPTH_FOLDER: &str = "depth";

/// `000042.png`: the image file of frame 42.
pub fn frame_image_name(frame: u32) -> String {
    format!("{frame:06}.png")
}

/// Writes frame `frame`'s RGB image (3 bytes per pixel, row-major) as `dir/frames/NNNNNN.png`.
pub fn write_frame_png(
    dir: &Path,
    frame: u32,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> Result<(), BundleError> {
    let folder = dir.join(FRAMES_FOLDER);
    let path = folder.join(frame_image_name(frame));
    if rgb.len() != width as usize * height as usize * 3 {
        return Err(BundleError::Image {
            path,
            reason: format!("{} bytes for a {width}x{height} RGB image", rgb.len()),
        });
    }
    std::fs::create_dir_all(&folder).map_err(|source| BundleError::Io {
        path: folder.clone(),
        source,
    })?;
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| BundleError::Image {
            path: path.clone(),
            reason: e.to_string(),
        })?;
    write_atomically(&path, &bytes)
}

/// Writes frame `frame`'s depth as `dir/depth/NNNNNN.png` (16-bit millimetres).
pub fn write_depth_png(dir: &Path, frame: u32, depth: &DepthImage) -> Result<(), BundleError> {
    let folder = dir.join(DEPTH_FOLDER);
    let path = folder.join(frame_image_name(frame));
    std::fs::create_dir_all(&folder).map_err(|source| BundleError::Io {
        path: folder.clone(),
        source,
    })?;
    // PNG stores 16-bit samples big-endian; the encoder takes them in native order.
    let samples: Vec<u8> = depth
        .to_millimetres()
        .iter()
        .flat_map(|mm| mm.to_ne_bytes())
        .collect();
    let size = depth.size();
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(&samples, size.width, size.height, image::ExtendedColorType::L16)
        .map_err(|e| BundleError::Image {
            path: path.clone(),
            reason: e.to_string(),
        })?;
    write_atomically(&path, &bytes)
}

/// Reads frame `frame`'s depth from `dir/depth/NNNNNN.png`; `Ok(None)` when the frame has none.
/// A PNG that is not 16-bit grey is refused: 8-bit depth would be a different scale.
pub fn read_depth_png(dir: &Path, frame: u32) -> Result<Option<DepthImage>, BundleError> {
    let path = dir.join(DEPTH_FOLDER).join(frame_image_name(frame));
    if !path.exists() {
        return Ok(None);
    }
    let bad = |reason: String| BundleError::Image {
        path: path.clone(),
        reason,
    };
    let image = image::open(&path).map_err(|e| bad(e.to_string()))?;
    let image::DynamicImage::ImageLuma16(grey) = image else {
        return Err(bad(format!(
            "a depth image must be 16-bit grey (millimetres), not {:?}",
            image.color()
        )));
    };
    let size = ImageSize::new(grey.width(), grey.height());
    DepthImage::from_millimetres(size, grey.as_raw())
        .map(Some)
        .map_err(|e| bad(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_real_pngs() {
        let dir = tempfile::tempdir().unwrap();
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        write_frame_png(dir.path(), 5, 4, 3, &rgb).unwrap();
        let img = image::open(dir.path().join("frames/000005.png"))
            .unwrap()
            .to_rgb8();
        assert_eq!(img.dimensions(), (4, 3));
        assert_eq!(img.into_raw(), rgb);
        let err = write_frame_png(dir.path(), 6, 4, 4, &rgb)
            .unwrap_err()
            .to_string();
        assert!(err.contains("000006.png") && err.contains("4x4"), "{err}");
    }

    #[test]
    fn depth_round_trips_through_16_bit_png_and_absent_depth_is_none() {
        let dir = tempfile::tempdir().unwrap();
        assert!(read_depth_png(dir.path(), 3).unwrap().is_none());
        let size = ImageSize::new(5, 2);
        let metres = vec![0.5, 1.25, f32::NAN, 3.0, 65.535, 0.0, 2.001, 9.999, 70.0, 0.1];
        let depth = DepthImage::from_metres(size, metres).unwrap();
        write_depth_png(dir.path(), 3, &depth).unwrap();
        let back = read_depth_png(dir.path(), 3).unwrap().unwrap();
        assert_eq!(back.size(), size);
        assert_eq!(back.to_millimetres(), depth.to_millimetres());
        assert_eq!(back.valid_count(), 7);
    }

    #[test]
    fn eight_bit_depth_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join(DEPTH_FOLDER)).unwrap();
        let path = dir.path().join(DEPTH_FOLDER).join(frame_image_name(0));
        image::GrayImage::new(4, 4).save(&path).unwrap();
        let e = read_depth_png(dir.path(), 0).unwrap_err();
        assert!(e.to_string().contains("16-bit grey"), "{e}");
    }
}
