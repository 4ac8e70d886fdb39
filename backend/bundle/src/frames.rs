//! The optional `frames/NNNNNN.png` images of a teach bundle.

use std::path::Path;

use image::ImageEncoder;

use crate::BundleError;
use crate::atomic::write_atomically;

/// Folder of a bundle's RGB images.
pub const FRAMES_FOLDER: &str = "frames";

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
}
