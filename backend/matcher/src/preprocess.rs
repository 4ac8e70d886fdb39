//! MASt3R / DUSt3R image preprocessing (the official `load_images` for any `size` other than 224).
//!
//! Steps, matching `shared/fixtures/mast3r-tiny/README.md` §4:
//!
//! 1. Decode the file and convert it to 8-bit RGB, after applying the EXIF orientation (where the
//!    decoder reports one). An alpha channel is dropped, as Pillow's `convert("RGB")` does.
//! 2. Let `S` be the longer side. Resize to `(round(W·size/S), round(H·size/S))` (Python's `round`,
//!    i.e. ties to even) with Pillow's LANCZOS filter when `S > size`, else with Pillow's BICUBIC.
//! 3. Centre `(W//2, H//2)`; half-extents `((2·cx)//16)·8` and `((2·cy)//16)·8`; for a square image
//!    the half-height becomes 3/4 of the half-width. Crop to that box, so both sides are multiples
//!    of 16.
//! 4. Normalise each byte `v` to `(v/255 − 0.5)/0.5` in `f32` and lay the result out as a
//!    channel-first `[1, 3, H, W]` tensor. `true_shape` is `(H, W)`.
//!
//! The resampler is a reimplementation of Pillow's separable convolution resampler
//! (`ImagingResample` for 8-bit images): per output pixel the filter support is scaled by the
//! downscale factor, the `f64` coefficients are normalised to sum to one, converted to 22-bit
//! fixed point (`PRECISION_BITS = 32 − 8 − 2`, rounded away from zero), accumulated in integers
//! starting from half an output level, shifted back and clamped to `0..=255`. The horizontal pass
//! runs first and the vertical pass second, each skipped when that side keeps its size, as Pillow
//! does. On the fixtures this reproduces Pillow's output exactly (see `tests/preprocess_parity.rs`).
//!
//! ```no_run
//! use candle_core::Device;
//! use mnav_matcher::preprocess::load_image;
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let img = load_image(std::path::Path::new("frame.jpg"), 512, &Device::Cpu)?;
//! assert_eq!(img.tensor.dims(), &[1, 3, img.height as usize, img.width as usize]);
//! # Ok(())
//! # }
//! ```

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use image::{DynamicImage, ImageDecoder, ImageReader};

/// Errors of the preprocessing step.
#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    /// The file could not be opened or read.
    #[error("cannot open image file {}: {source}", path.display())]
    Open {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not an image in a supported format, or it is corrupt.
    #[error("cannot decode image file {} (not a supported PNG/JPEG image, or corrupt): {source}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// An RGB buffer whose length does not match `width * height * 3`.
    #[error("RGB buffer has {got} bytes, expected {expected} for {width}x{height}x3")]
    BufferSize {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// `width * height * 3`.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// The image (or the target size) is too small to give a non-empty 16-aligned crop.
    #[error(
        "image of {width}x{height} resized to long side {size} gives an empty crop (sides must reach 16 px after resizing)"
    )]
    TooSmall {
        /// Original width.
        width: u32,
        /// Original height.
        height: u32,
        /// Target long side.
        size: u32,
    },
    /// A candle error while building the tensor.
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
}

/// Pillow's resampling filters used by the preprocessing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResampleFilter {
    /// Lanczos with `a = 3` (support 3), used when downscaling.
    Lanczos,
    /// Keys' cubic with `a = −0.5` (support 2), used when upscaling or keeping the size.
    Bicubic,
}

impl ResampleFilter {
    fn support(self) -> f64 {
        match self {
            Self::Lanczos => 3.0,
            Self::Bicubic => 2.0,
        }
    }

    fn eval(self, x: f64) -> f64 {
        match self {
            Self::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
            Self::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
        }
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

/// One preprocessed image, ready for the network.
#[derive(Debug, Clone)]
pub struct PreparedImage {
    /// Normalised image, `f32` `[1, 3, height, width]`, values in `[−1, 1]`.
    pub tensor: Tensor,
    /// The 8-bit RGB pixels after resize and crop, row-major, `height * width * 3` bytes.
    pub rgb: Vec<u8>,
    /// Width of the model input (a multiple of 16).
    pub width: u32,
    /// Height of the model input (a multiple of 16).
    pub height: u32,
    /// `(width, height)` of the decoded image (after the EXIF orientation).
    pub original_size: (u32, u32),
    /// `(width, height)` after resizing, before cropping.
    pub resized_size: (u32, u32),
    /// Crop box `(left, top, right, bottom)` in the resized image.
    pub crop: (u32, u32, u32, u32),
}

impl PreparedImage {
    /// The official `true_shape`: `(height, width)`.
    pub fn true_shape(&self) -> (u32, u32) {
        (self.height, self.width)
    }
}

/// Decodes `path` and preprocesses it for a model with long side `size` (512 for the released
/// checkpoint). See the [module documentation](self).
pub fn load_image(path: &Path, size: u32, device: &Device) -> Result<PreparedImage, PreprocessError> {
    let (rgb, width, height) = decode_rgb(path)?;
    prepare_rgb(&rgb, width, height, size, device)
}

/// Decodes an image file to 8-bit RGB (EXIF orientation applied, alpha dropped); returns the
/// pixels and `(width, height)`.
pub fn decode_rgb(path: &Path) -> Result<(Vec<u8>, u32, u32), PreprocessError> {
    let open_err = |source| PreprocessError::Open {
        path: path.to_path_buf(),
        source,
    };
    let decode_err = |source| PreprocessError::Decode {
        path: path.to_path_buf(),
        source,
    };
    let reader = ImageReader::open(path)
        .map_err(open_err)?
        .with_guessed_format()
        .map_err(open_err)?;
    let mut decoder = reader.into_decoder().map_err(decode_err)?;
    // A broken EXIF block is not worth failing over: fall back to no transform.
    let orientation = decoder
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    let mut img = DynamicImage::from_decoder(decoder).map_err(decode_err)?;
    img.apply_orientation(orientation);
    let rgb = img.to_rgb8();
    let (w, h) = rgb.dimensions();
    Ok((rgb.into_raw(), w, h))
}

/// Preprocesses an in-memory 8-bit RGB image (`width * height * 3` bytes, row-major).
pub fn prepare_rgb(
    rgb: &[u8],
    width: u32,
    height: u32,
    size: u32,
    device: &Device,
) -> Result<PreparedImage, PreprocessError> {
    let expected = width as usize * height as usize * 3;
    if rgb.len() != expected {
        return Err(PreprocessError::BufferSize {
            width,
            height,
            expected,
            got: rgb.len(),
        });
    }
    let too_small = PreprocessError::TooSmall { width, height, size };
    let (rw, rh) = resized_size(width, height, size);
    if rw == 0 || rh == 0 || width == 0 || height == 0 {
        return Err(too_small);
    }
    let filter = filter_for(width, height, size);
    let resized = resample_rgb(rgb, width, height, rw, rh, filter);
    let crop = crop_box(rw, rh);
    let (l, t, r, b) = crop;
    if r <= l || b <= t {
        return Err(too_small);
    }
    let (cw, ch) = ((r - l) as usize, (b - t) as usize);
    let mut out = Vec::with_capacity(cw * ch * 3);
    for y in t as usize..b as usize {
        let row = (y * rw as usize + l as usize) * 3;
        out.extend_from_slice(&resized[row..row + cw * 3]);
    }
    let tensor = normalise(&out, cw, ch, device)?;
    Ok(PreparedImage {
        tensor,
        rgb: out,
        width: cw as u32,
        height: ch as u32,
        original_size: (width, height),
        resized_size: (rw, rh),
        crop,
    })
}

/// The size after the official resize: `(round(W·size/S), round(H·size/S))` with `S = max(W, H)`
/// and Python's round-half-to-even.
pub fn resized_size(width: u32, height: u32, size: u32) -> (u32, u32) {
    let s = f64::from(width.max(height));
    if s == 0.0 {
        return (0, 0);
    }
    let r = |x: u32| (f64::from(x) * f64::from(size) / s).round_ties_even() as u32;
    (r(width), r(height))
}

/// The filter the official code picks: LANCZOS when the long side shrinks, else BICUBIC.
pub fn filter_for(width: u32, height: u32, size: u32) -> ResampleFilter {
    if width.max(height) > size {
        ResampleFilter::Lanczos
    } else {
        ResampleFilter::Bicubic
    }
}

/// The official centre crop `(left, top, right, bottom)` of a `width` x `height` (resized) image.
pub fn crop_box(width: u32, height: u32) -> (u32, u32, u32, u32) {
    let (cx, cy) = (width / 2, height / 2);
    let half_w = ((2 * cx) / 16) * 8;
    let mut half_h = ((2 * cy) / 16) * 8;
    if width == height {
        // half_w is a multiple of 8, so 3/4 of it is an integer.
        half_h = 3 * half_w / 4;
    }
    (cx - half_w, cy - half_h, cx + half_w, cy + half_h)
}

/// `(v/255 − 0.5)/0.5` in `f32`, channel-first `[1, 3, h, w]`.
fn normalise(rgb: &[u8], w: usize, h: usize, device: &Device) -> Result<Tensor, PreprocessError> {
    let n = w * h;
    let mut data = vec![0f32; 3 * n];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            data[c * n + i] = (f32::from(px[c]) / 255.0 - 0.5) / 0.5;
        }
    }
    Ok(Tensor::from_vec(data, (1, 3, h, w), device)?)
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Per-output-pixel fixed-point filter taps along one axis.
struct Taps {
    ksize: usize,
    /// `(first input index, number of taps)` per output pixel.
    bounds: Vec<(usize, usize)>,
    /// `out_size * ksize` fixed-point weights.
    weights: Vec<i32>,
}

fn precompute_taps(in_size: usize, out_size: usize, filter: ResampleFilter) -> Taps {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut weights = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    let inv = 1.0 / filterscale;
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        // C's `(int)` truncation, then clamping, as in Pillow.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64)
            .min(in_size as i64)
            .max(xmin as i64) as usize;
        let count = (xmax - xmin).min(ksize);
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(count) {
            let w = filter.eval(((x + xmin) as f64 - center + 0.5) * inv);
            *kx = w;
            ww += w;
        }
        let row = &mut weights[xx * ksize..xx * ksize + count];
        for (dst, &w) in row.iter_mut().zip(&k[..count]) {
            let w = if ww != 0.0 { w / ww } else { w };
            let scaled = w * f64::from(1u32 << PRECISION_BITS);
            *dst = if w < 0.0 {
                (-0.5 + scaled) as i32
            } else {
                (0.5 + scaled) as i32
            };
        }
        bounds.push((xmin, count));
    }
    Taps {
        ksize,
        bounds,
        weights,
    }
}

#[inline]
fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes an 8-bit RGB image with Pillow's separable resampler (horizontal pass, then vertical).
///
/// `rgb` must hold `in_w * in_h * 3` bytes; the result holds `out_w * out_h * 3`. A pass whose side
/// keeps its size is skipped, as in Pillow (`Image.resize` to the same size is a plain copy).
pub fn resample_rgb(
    rgb: &[u8],
    in_w: u32,
    in_h: u32,
    out_w: u32,
    out_h: u32,
    filter: ResampleFilter,
) -> Vec<u8> {
    let (in_w, in_h, out_w, out_h) = (in_w as usize, in_h as usize, out_w as usize, out_h as usize);
    let half = 1i64 << (PRECISION_BITS - 1);
    let horizontal;
    let (src, src_w): (&[u8], usize) = if out_w != in_w {
        let taps = precompute_taps(in_w, out_w, filter);
        let mut out = vec![0u8; out_w * in_h * 3];
        for y in 0..in_h {
            let src_row = &rgb[y * in_w * 3..(y + 1) * in_w * 3];
            let dst_row = &mut out[y * out_w * 3..(y + 1) * out_w * 3];
            for (xx, dst) in dst_row.chunks_exact_mut(3).enumerate() {
                let (xmin, count) = taps.bounds[xx];
                let k = &taps.weights[xx * taps.ksize..xx * taps.ksize + count];
                let mut acc = [half; 3];
                for (x, &w) in k.iter().enumerate() {
                    let p = (xmin + x) * 3;
                    for c in 0..3 {
                        acc[c] += i64::from(src_row[p + c]) * i64::from(w);
                    }
                }
                for c in 0..3 {
                    dst[c] = clip8(acc[c]);
                }
            }
        }
        horizontal = out;
        (&horizontal, out_w)
    } else {
        (rgb, in_w)
    };
    if out_h == in_h {
        return src.to_vec();
    }
    let taps = precompute_taps(in_h, out_h, filter);
    let stride = src_w * 3;
    let mut out = vec![0u8; out_h * stride];
    for yy in 0..out_h {
        let (ymin, count) = taps.bounds[yy];
        let k = &taps.weights[yy * taps.ksize..yy * taps.ksize + count];
        let dst_row = &mut out[yy * stride..(yy + 1) * stride];
        for (i, dst) in dst_row.iter_mut().enumerate() {
            let mut acc = half;
            for (y, &w) in k.iter().enumerate() {
                acc += i64::from(src[(ymin + y) * stride + i]) * i64::from(w);
            }
            *dst = clip8(acc);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_crops_follow_the_table() {
        assert_eq!(resized_size(100, 80, 64), (64, 51));
        assert_eq!(resized_size(50, 90, 64), (36, 64));
        assert_eq!(crop_box(64, 64), (0, 8, 64, 56));
        assert_eq!(crop_box(36, 64), (2, 0, 34, 64));
        assert_eq!(filter_for(30, 40, 64), ResampleFilter::Bicubic);
        assert_eq!(filter_for(70, 70, 64), ResampleFilter::Lanczos);
        // The released model's size: a VGA frame becomes 512x384 with no crop.
        assert_eq!(resized_size(640, 480, 512), (512, 384));
        assert_eq!(crop_box(512, 384), (0, 0, 512, 384));
        let out = prepare_rgb(&vec![0u8; 640 * 480 * 3], 640, 480, 512, &Device::Cpu);
        let out = out.unwrap();
        assert_eq!(out.tensor.dims(), &[1, 3, 384, 512]);
        assert_eq!(out.true_shape(), (384, 512));
    }

    #[test]
    fn constant_image_stays_constant() {
        let rgb = vec![77u8; 37 * 23 * 3];
        for f in [ResampleFilter::Lanczos, ResampleFilter::Bicubic] {
            let out = resample_rgb(&rgb, 37, 23, 16, 50, f);
            assert_eq!(out.len(), 16 * 50 * 3);
            assert!(out.iter().all(|&v| v == 77));
        }
    }

    #[test]
    fn bad_buffer_and_tiny_images_are_errors() {
        let dev = Device::Cpu;
        assert!(matches!(
            prepare_rgb(&[0u8; 5], 2, 2, 64, &dev),
            Err(PreprocessError::BufferSize { .. })
        ));
        assert!(matches!(
            prepare_rgb(&[0u8; 3 * 200], 200, 1, 64, &dev),
            Err(PreprocessError::TooSmall { .. })
        ));
    }
}
