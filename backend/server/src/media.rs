//! Images the dashboard shows: camera frames as JPEG, WayPixel costmaps colour-mapped as PNG.

use image::ImageEncoder;
use mnav_core::WayPixelCostmap;

/// JPEG quality of the camera stream.
const JPEG_QUALITY: u8 = 80;

/// The colour map's stops, low cost (near the goal) to high: yellow → orange → magenta → blue.
const STOPS: [[f32; 3]; 5] = [
    [252.0, 253.0, 191.0],
    [252.0, 137.0, 97.0],
    [183.0, 55.0, 121.0],
    [81.0, 18.0, 124.0],
    [0.0, 0.0, 4.0],
];

/// The colour of a cost normalised to `0..=1` (0 = at the goal).
pub fn colour(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f32;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round() as u8)
}

/// RGB to JPEG.
pub fn jpeg(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::with_capacity(rgb.len() / 8);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY).encode(
        rgb,
        width,
        height,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(out)
}

/// The costmap as an RGBA PNG: colour by cost relative to the view's largest finite cost,
/// transparent where unreachable or invalid. Returns the PNG and the largest cost (the legend's
/// top, metres).
pub fn costmap_png(costmap: &WayPixelCostmap) -> Result<(Vec<u8>, f32), image::ImageError> {
    let max = costmap
        .costs
        .iter()
        .copied()
        .filter(|c| c.is_finite())
        .fold(0f32, f32::max);
    let scale = if max > 0.0 { 1.0 / max } else { 0.0 };
    let mut rgba = Vec::with_capacity(costmap.costs.len() * 4);
    for &c in &costmap.costs {
        if c.is_finite() {
            let [r, g, b] = colour(c * scale);
            rgba.extend_from_slice(&[r, g, b, 255]);
        } else {
            rgba.extend_from_slice(&[0, 0, 0, 0]);
        }
    }
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out).write_image(
        &rgba,
        costmap.size.width,
        costmap.size.height,
        image::ExtendedColorType::Rgba8,
    )?;
    Ok((out, max))
}

/// A goal region as a PNG mask (white, opaque inside; transparent outside).
pub fn mask_png(width: u32, height: u32, pixels: &[mnav_core::Pixel]) -> Result<Vec<u8>, image::ImageError> {
    let mut rgba = vec![0u8; width as usize * height as usize * 4];
    for p in pixels {
        if p.x < width && p.y < height {
            let i = (p.y as usize * width as usize + p.x as usize) * 4;
            rgba[i..i + 4].copy_from_slice(&[255, 255, 255, 255]);
        }
    }
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out).write_image(
        &rgba,
        width,
        height,
        image::ExtendedColorType::Rgba8,
    )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mnav_core::ImageSize;

    #[test]
    fn colour_map_runs_from_light_to_dark_and_clamps() {
        assert_eq!(colour(0.0), [252, 253, 191]);
        assert_eq!(colour(1.0), [0, 0, 4]);
        assert_eq!(colour(-3.0), colour(0.0));
        assert_eq!(colour(7.0), colour(1.0));
        let lum = |c: [u8; 3]| u32::from(c[0]) + u32::from(c[1]) + u32::from(c[2]);
        let mut last = u32::MAX;
        for k in 0..=20 {
            let l = lum(colour(k as f32 / 20.0));
            assert!(l <= last, "darker with cost");
            last = l;
        }
    }

    #[test]
    fn costmap_png_is_transparent_where_unreachable() {
        let costmap = WayPixelCostmap {
            size: ImageSize::new(3, 1),
            costs: vec![0.0, 2.0, f32::INFINITY],
        };
        let (png, max) = costmap_png(&costmap).unwrap();
        assert_eq!(max, 2.0);
        let img = image::load_from_memory(&png).unwrap().to_rgba8();
        assert_eq!(img.get_pixel(0, 0).0, [252, 253, 191, 255]);
        assert_eq!(img.get_pixel(1, 0).0, [0, 0, 4, 255]);
        assert_eq!(img.get_pixel(2, 0).0[3], 0);
    }
}
