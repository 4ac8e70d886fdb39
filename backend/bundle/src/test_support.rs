//! Helpers for this crate's unit tests.

use std::path::Path;

use mnav_core::{ImageSize, PairMatches, Pixel, Pointmap, TeachRun};

use crate::npy::{MAGIC, NpyElement, encode_npy};

/// A version 1.0 `.npy` file with a hand-written header (for dtypes and flags the writer never emits).
pub fn raw_npy(descr: &str, fortran_order: bool, shape: &str, data: &[u8]) -> Vec<u8> {
    let fortran = if fortran_order { "True" } else { "False" };
    let header = format!("{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {shape}, }}\n");
    let mut out = MAGIC.to_vec();
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&u16::try_from(header.len()).unwrap().to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// Writes `np.save`-style bytes of `data` to `path`, replacing any file there.
pub fn put_npy<T: NpyElement>(path: &Path, shape: &[usize], data: &[T]) {
    std::fs::write(path, encode_npy(shape, data).unwrap()).unwrap();
}

/// A small valid run: `frames` frames of `size`, pixel `(x, y)` of frame `t` at `(x, y, t + 1)` except
/// one NaN and one z < 0 point, confidences when asked, and matches between neighbouring frames.
pub fn sample_run(size: ImageSize, frames: u32, with_confidences: bool) -> TeachRun {
    let pointmaps: Vec<Pointmap> = (0..frames)
        .map(|t| {
            let mut points: Vec<[f32; 3]> = (0..size.pixel_count() as u32)
                .map(|i| {
                    let p = size.pixel(i);
                    [p.x as f32, p.y as f32, t as f32 + 1.0]
                })
                .collect();
            points[0] = [f32::NAN; 3];
            if let Some(last) = points.last_mut() {
                last[2] = -1.0;
            }
            Pointmap::new(size, points).unwrap()
        })
        .collect();
    let confidences = if with_confidences {
        (0..frames)
            .map(|t| vec![1.0 + t as f32; size.pixel_count()])
            .collect()
    } else {
        Vec::new()
    };
    let corner = Pixel::new(size.width - 1, size.height - 1);
    let pairs = (1..frames)
        .map(|b| PairMatches {
            frame_a: b - 1,
            frame_b: b,
            matches: vec![(Pixel::new(0, 0), corner), (corner, corner)],
        })
        .collect();
    TeachRun {
        pointmaps,
        confidences,
        pairs,
    }
}

/// Whether two runs hold the same data, comparing floats bit for bit (so NaN equals NaN).
pub fn same_run(a: &TeachRun, b: &TeachRun) -> bool {
    let point_bits = |run: &TeachRun| -> Vec<(ImageSize, Vec<[u32; 3]>)> {
        run.pointmaps
            .iter()
            .map(|pm| {
                (
                    pm.size(),
                    pm.points().iter().map(|p| p.map(f32::to_bits)).collect(),
                )
            })
            .collect()
    };
    let confidence_bits = |run: &TeachRun| -> Vec<Vec<u32>> {
        run.confidences
            .iter()
            .map(|c| c.iter().map(|v| v.to_bits()).collect())
            .collect()
    };
    point_bits(a) == point_bits(b) && confidence_bits(a) == confidence_bits(b) && a.pairs == b.pairs
}
