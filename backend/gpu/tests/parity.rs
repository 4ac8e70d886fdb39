//! The WGSL kernels against the CPU code on the software adapter (Mesa's lavapipe, what CI has):
//! dense costmaps and bridging costs within 1e-4 relative, nearest-neighbour look-ups and reciprocal
//! matches identical.
//!
//! These tests need a software Vulkan or GL adapter (`apt-get install mesa-vulkan-drivers`; `.ci/run`
//! installs it) and fail without one rather than pass vacuously.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::OnceLock;

use mnav_core::costmap::{CostSources, dense_costmap, min_plus_distance_at};
use mnav_core::{ImageSize, Pixel, Pointmap};
use mnav_gpu::{AdapterChoice, GpuCompute, GpuDescriptorSearch};
use mnav_matcher::matching::{
    DescMap, MatchOptions, fast_reciprocal_nns, fast_reciprocal_nns_with, synthetic_descriptors,
};
use proptest::prelude::*;

fn gpu() -> &'static GpuCompute {
    static GPU: OnceLock<GpuCompute> = OnceLock::new();
    GPU.get_or_init(|| {
        GpuCompute::new(AdapterChoice::Software)
            .expect("a software wgpu adapter (install mesa-vulkan-drivers)")
    })
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A pointmap of a tilted plane with bumps; every 17th point invalid (NaN), a few behind the camera.
fn pointmap(w: u32, h: u32, seed: u64) -> Pointmap {
    let mut rng = Rng(seed | 1);
    let mut points = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let z = 1.0 + 4.0 * y as f32 / h as f32 + 0.1 * rng.next();
            let p = if i % 17 == 5 {
                [f32::NAN; 3]
            } else {
                [
                    (x as f32 - w as f32 / 2.0) * z / 200.0,
                    (y as f32 - h as f32 / 2.0) * z / 200.0,
                    z,
                ]
            };
            points.push(p);
        }
    }
    Pointmap::new(ImageSize { width: w, height: h }, points).unwrap()
}

fn sources(n: usize, seed: u64) -> CostSources {
    let mut rng = Rng(seed | 1);
    let points: Vec<[f32; 3]> = (0..n)
        .map(|_| {
            [
                rng.next() * 4.0 - 2.0,
                rng.next() * 3.0 - 1.5,
                1.0 + 5.0 * rng.next(),
            ]
        })
        .collect();
    let costs: Vec<f32> = (0..n).map(|_| 20.0 * rng.next()).collect();
    CostSources::new(&points, &costs)
}

fn assert_close(gpu: &[f32], cpu: &[f32]) {
    assert_eq!(gpu.len(), cpu.len());
    for (i, (g, c)) in gpu.iter().zip(cpu).enumerate() {
        if c.is_infinite() {
            assert!(g.is_infinite(), "item {i}: gpu {g}, cpu {c}");
        } else {
            assert!(
                (g - c).abs() <= 1e-4 * c.abs().max(1.0),
                "item {i}: gpu {g}, cpu {c}"
            );
        }
    }
}

#[test]
fn dense_costmap_equals_the_cpu_path() {
    for (w, h, n, seed) in [(64, 48, 700, 1), (37, 23, 1, 2), (96, 80, 3000, 3)] {
        let pm = pointmap(w, h, seed);
        let src = sources(n, seed + 10);
        let cpu = dense_costmap(&pm, &src);
        let gpu = gpu().dense_costmap(&pm, &src).unwrap();
        assert_eq!(gpu.size, cpu.size);
        assert_close(&gpu.costs, &cpu.costs);
        assert!(cpu.costs.iter().any(|c| c.is_infinite()) && cpu.costs.iter().any(|c| c.is_finite()));
    }
}

#[test]
fn no_sources_give_infinite_costs() {
    let pm = pointmap(20, 10, 4);
    let gpu = gpu().dense_costmap(&pm, &CostSources::new(&[], &[])).unwrap();
    assert!(gpu.costs.iter().all(|c| c.is_infinite()));
}

#[test]
fn bridging_costs_equal_the_cpu_path() {
    let pm = pointmap(64, 48, 5);
    let src = sources(400, 6);
    let mut rng = Rng(7);
    let mut pixels: Vec<Pixel> = (0..2000)
        .map(|_| Pixel {
            x: (rng.next() * 64.0) as u32,
            y: (rng.next() * 48.0) as u32,
        })
        .collect();
    // Outside the image: +inf, as on the CPU.
    pixels.push(Pixel { x: 64, y: 3 });
    let cpu = min_plus_distance_at(&pm, &pixels, &src);
    let gpu = gpu().min_plus_distance_at(&pm, &pixels, &src).unwrap();
    assert_close(&gpu, &cpu);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, failure_persistence: None, ..ProptestConfig::default() })]
    #[test]
    fn min_plus_matches_a_brute_force(
        queries in prop::collection::vec((-5f32..5.0, -5f32..5.0, -5f32..5.0, prop::bool::weighted(0.9)), 1..300),
        srcs in prop::collection::vec((-5f32..5.0, -5f32..5.0, -5f32..5.0, 0f32..10.0), 0..600),
    ) {
        let q: Vec<[f32; 4]> = queries.iter().map(|&(x, y, z, v)| [x, y, z, if v { 1.0 } else { 0.0 }]).collect();
        let s: Vec<[f32; 4]> = srcs.iter().map(|&(x, y, z, c)| [x, y, z, c]).collect();
        let want: Vec<f32> = q
            .iter()
            .map(|q| {
                if q[3] == 0.0 {
                    return f32::INFINITY;
                }
                s.iter().fold(f32::INFINITY, |b, s| {
                    let d = ((q[0] - s[0]).powi(2) + (q[1] - s[1]).powi(2) + (q[2] - s[2]).powi(2)).sqrt();
                    b.min(d + s[3])
                })
            })
            .collect();
        let got = gpu().min_plus(&q, &s).unwrap();
        assert_close(&got, &want);
    }
}

#[test]
fn reciprocal_matches_are_identical_on_the_gpu() {
    let (h, w, d) = (48, 64, 24);
    let a = synthetic_descriptors(h, w, d, 0.0, 11);
    let b = synthetic_descriptors(h, w, d, 3.0, 12);
    let (m1, m2) = (
        DescMap::new(h, w, d, &a).unwrap(),
        DescMap::new(h, w, d, &b).unwrap(),
    );
    let options = MatchOptions {
        subsample: 4,
        ..Default::default()
    };
    let cpu = fast_reciprocal_nns(&m1, &m2, &options).unwrap();
    let on_gpu = fast_reciprocal_nns_with(&m1, &m2, &options, &GpuDescriptorSearch { gpu: gpu() }).unwrap();
    assert!(cpu.idx1.len() > 50, "{} matches", cpu.idx1.len());
    assert_eq!(on_gpu, cpu);
}

#[test]
fn nearest_by_dot_is_the_first_largest_dot_product() {
    let (n, d) = (1000, 24);
    let targets = synthetic_descriptors(1, n, d, 0.0, 21);
    let mut queries = synthetic_descriptors(1, 70, d, 0.5, 22);
    // A query equal to a target that appears twice: the first copy wins.
    let mut targets_dup = targets.clone();
    targets_dup[900 * d..901 * d].copy_from_slice(&targets[100 * d..101 * d]);
    queries[..d].copy_from_slice(&targets[100 * d..101 * d]);
    let got = gpu().nearest_by_dot(&targets_dup, &queries, d).unwrap();
    for (qi, q) in queries.chunks_exact(d).enumerate() {
        let dots: Vec<f64> = targets_dup
            .chunks_exact(d)
            .map(|t| t.iter().zip(q).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum())
            .collect();
        let best = (0..n).fold(0, |b, j| if dots[j] > dots[b] { j } else { b });
        assert!(
            got[qi] == best || (dots[best] - dots[got[qi]]).abs() < 1e-6,
            "query {qi}: {} vs {best}",
            got[qi]
        );
    }
    assert_eq!(got[0], 100);
}

#[test]
fn bad_search_inputs_are_refused() {
    let g = gpu();
    assert!(
        g.nearest_by_dot(&[0.0; 66], &[0.0; 33], 33).is_err(),
        "dimension above 32"
    );
    assert!(g.nearest_by_dot(&[], &[0.0; 4], 4).is_err(), "no targets");
    assert!(
        g.nearest_by_dot(&[0.0; 8], &[0.0; 5], 4).is_err(),
        "ragged queries"
    );
    assert!(g.nearest_by_dot(&[0.0; 8], &[], 4).unwrap().is_empty());
    assert!(!g.is_lost());
    assert!(g.adapter().software);
}

/// Mesa's software rasterisers end any shader loop after 65,535 iterations without a word; the
/// kernels work in chunks so that long searches are not cut short.
#[test]
fn searches_longer_than_a_software_loop_limit_reach_the_end() {
    let d = 24;
    let n = 70_000;
    let mut targets = synthetic_descriptors(1, n, d, 0.0, 31);
    let query = synthetic_descriptors(1, 1, d, 100.0, 32);
    targets[(n - 1) * d..].copy_from_slice(&query);
    assert_eq!(gpu().nearest_by_dot(&targets, &query, d).unwrap(), vec![n - 1]);
    let mut srcs = vec![[0.0, 0.0, 10.0, 100.0]; n];
    srcs[n - 1] = [0.0, 0.0, 2.0, 0.5];
    assert_eq!(gpu().min_plus(&[[0.0, 0.0, 1.0, 1.0]], &srcs).unwrap(), vec![1.5]);
}
