//! Fast reciprocal nearest neighbours on a synthetic 512×384 pair with 24-dim descriptors (the issue's
//! target: ≤ 1 s per pair on this CPU), and the backbone's element-wise kernels at the released
//! size. `cargo bench -p mnav-matcher`.

use criterion::{Criterion, criterion_group, criterion_main};
use mnav_matcher::matching::{DescMap, MatchOptions, NnBackend, fast_reciprocal_nns, synthetic_descriptors};

fn matching(c: &mut Criterion) {
    let (h, w, d) = (384, 512, 24);
    let a = synthetic_descriptors(h, w, d, 0.0, 0x9e37_79b9_7f4a_7c15);
    let b = synthetic_descriptors(h, w, d, 5.0, 0x2545_f491_4f6c_dd1d);
    let (Ok(m1), Ok(m2)) = (DescMap::new(h, w, d, &a), DescMap::new(h, w, d, &b)) else {
        return;
    };
    let mut group = c.benchmark_group("fast_reciprocal_nns_512x384");
    group.sample_size(10);
    for (subsample, backend) in [(8usize, NnBackend::Loop), (8, NnBackend::Gemm)] {
        let options = MatchOptions {
            subsample,
            backend,
            ..Default::default()
        };
        group.bench_function(format!("subsample{subsample}_{backend:?}"), |bench| {
            bench.iter(|| fast_reciprocal_nns(&m1, &m2, &options))
        });
    }
    group.finish();
}

/// The element-wise work of one encoder layer of the released model on a pair (2 × 768 tokens):
/// softmax over 16 heads' 768×768 logits, GELU over the 4096-wide MLP.
fn kernels(c: &mut Criterion) {
    use mnav_matcher::kernels::{gelu_erf_in_place, softmax_rows_in_place};
    let logits: Vec<f32> = synthetic_descriptors(1, 768 * 16, 768, 0.0, 7)
        .iter()
        .map(|v| v * 20.0)
        .collect();
    let hidden: Vec<f32> = synthetic_descriptors(1, 1536, 4096, 0.0, 9)
        .iter()
        .map(|v| v * 60.0)
        .collect();
    let mut group = c.benchmark_group("backbone_kernels");
    group.sample_size(10);
    group.bench_function("softmax_16x768x768", |bench| {
        bench.iter_batched_ref(
            || logits.clone(),
            |x| softmax_rows_in_place(x, 768),
            criterion::BatchSize::LargeInput,
        )
    });
    group.bench_function("gelu_1536x4096", |bench| {
        bench.iter_batched_ref(
            || hidden.clone(),
            |x| gelu_erf_in_place(x),
            criterion::BatchSize::LargeInput,
        )
    });
    group.finish();
}

criterion_group!(benches, matching, kernels);
criterion_main!(benches);
