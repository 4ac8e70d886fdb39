//! The transformer kernels (`mnav_gpu::nn`) against the CPU kernels MASt3R runs on
//! (`mnav_matcher::kernels`), on the software adapter, at sizes that are not multiples of the tiles
//! and at MASt3R's head sizes. f32 on both sides: the differences are summation order.
//!
//! Needs a software Vulkan or GL adapter (`mesa-vulkan-drivers`; `.ci/run` installs it) and fails
//! without one rather than pass vacuously.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, OnceLock};

use mnav_gpu::nn::{Heads, Rope};
use mnav_gpu::{AdapterChoice, GpuCompute, GpuNn};
use mnav_matcher::kernels::{self, HeadsIn, MatMut, MatRef, Threads};

fn nn() -> &'static Arc<GpuNn> {
    static NN: OnceLock<Arc<GpuNn>> = OnceLock::new();
    NN.get_or_init(|| {
        let gpu = GpuCompute::new(AdapterChoice::Software)
            .expect("a software wgpu adapter (install mesa-vulkan-drivers)");
        Arc::new(GpuNn::new(Arc::new(gpu)).unwrap())
    })
}

/// Values in [−1, 1) from a seed.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Largest |a − b| / (1 + |b|).
fn error(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
        .fold(0.0, f32::max)
}

#[test]
fn linear_layers_agree_with_the_cpu_product() {
    let nn = nn();
    // (rows, out, in): ragged tiles, a single row, and a MASt3R-like block (1024 → 256 of 77 rows).
    for (m, n, k, seed) in [
        (77, 96, 50, 1),
        (1, 7, 3, 2),
        (130, 65, 129, 3),
        (77, 256, 1024, 4),
    ] {
        let (x, w, b) = (
            values(m * k, seed),
            values(n * k, seed + 10),
            values(n, seed + 20),
        );
        let residual = values(m * n, seed + 30);
        let mut want = residual.clone();
        kernels::matmul(
            MatMut::row_major(&mut want, m, n).unwrap(),
            MatRef::row_major(&x, m, k).unwrap(),
            MatRef::row_major(&w, n, k).unwrap().t(),
            true,
            Threads::One,
        )
        .unwrap();
        kernels::add_bias_rows(&mut want, &b);
        let (gx, gw, gb) = (
            nn.upload(&x).unwrap(),
            nn.upload(&w).unwrap(),
            nn.upload(&b).unwrap(),
        );
        let out = nn.upload(&residual).unwrap();
        nn.linear(&gx, m, &gw, Some(&gb), (n, k), &out, true).unwrap();
        let got = nn.read(&out).unwrap();
        let e = error(&got, &want);
        assert!(e <= 2e-6 * (k as f32).sqrt(), "{m}×{n}×{k}: {e:e}");
        // Without bias or residual: the bare product.
        let bare = nn.zeros(m * n).unwrap();
        nn.linear(&gx, m, &gw, None, (n, k), &bare, false).unwrap();
        let mut product = vec![0f32; m * n];
        kernels::matmul(
            MatMut::row_major(&mut product, m, n).unwrap(),
            MatRef::row_major(&x, m, k).unwrap(),
            MatRef::row_major(&w, n, k).unwrap().t(),
            false,
            Threads::One,
        )
        .unwrap();
        assert!(error(&nn.read(&bare).unwrap(), &product) <= 2e-6 * (k as f32).sqrt());
    }
    // A layer run as blocks of its output columns (weights past one binding) gives the whole.
    let (m, n, k) = (9, 70, 33);
    let (x, w, b) = (values(m * k, 40), values(n * k, 41), values(n, 42));
    let gx = nn.upload(&x).unwrap();
    let whole = nn.zeros(m * n).unwrap();
    nn.linear(
        &gx,
        m,
        &nn.upload(&w).unwrap(),
        Some(&nn.upload(&b).unwrap()),
        (n, k),
        &whole,
        false,
    )
    .unwrap();
    let blocks = nn.zeros(m * n).unwrap();
    for (first, count) in [(0, 30), (30, 40)] {
        let wb = nn.upload(&w[first * k..(first + count) * k]).unwrap();
        let bb = nn.upload(&b[first..first + count]).unwrap();
        nn.linear_columns(&gx, m, &wb, Some(&bb), (count, k), (&blocks, n, first), false)
            .unwrap();
    }
    assert_eq!(nn.read(&blocks).unwrap(), nn.read(&whole).unwrap());
    // Shapes that do not fit are refused, naming the operand.
    let x = nn.zeros(12).unwrap();
    let err = nn.linear(&x, 3, &x, None, (2, 5), &x, false).unwrap_err();
    assert!(err.to_string().contains("linear input"), "{err}");
}

#[test]
fn layer_norm_and_gelu_agree_with_the_cpu_kernels() {
    let nn = nn();
    for (rows, cols) in [(5, 1024), (33, 768), (2, 7)] {
        let x: Vec<f32> = values(rows * cols, 7).iter().map(|v| 3.0 * v + 0.5).collect();
        let (w, b) = (values(cols, 8), values(cols, 9));
        let mut want = vec![0f32; x.len()];
        kernels::layer_norm(&x, &w, &b, 1e-6, &mut want).unwrap();
        let (gx, gw, gb) = (
            nn.upload(&x).unwrap(),
            nn.upload(&w).unwrap(),
            nn.upload(&b).unwrap(),
        );
        let out = nn.zeros(x.len()).unwrap();
        nn.layer_norm(&gx, &gw, &gb, 1e-6, &out).unwrap();
        let e = error(&nn.read(&out).unwrap(), &want);
        assert!(e <= 1e-5, "{rows}×{cols}: {e:e}");
    }
    // GELU over the erf polynomial's whole range and past it.
    let x: Vec<f32> = values(70_001, 11).iter().map(|v| 7.0 * v).collect();
    let mut want = x.clone();
    kernels::gelu_erf_in_place(&mut want);
    let gx = nn.upload(&x).unwrap();
    nn.gelu(&gx).unwrap();
    let e = error(&nn.read(&gx).unwrap(), &want);
    assert!(e <= 1e-6, "GELU: {e:e}");
}

/// The CPU path of one attention: RoPE2D on copies of q and k (q also scaled), then attention.
#[allow(clippy::too_many_arguments)]
fn cpu_attention(
    (q, q_stride, q_offset, nq): (&[f32], usize, usize, usize),
    (kv, k_stride, k_offset, v_offset, nk): (&[f32], usize, usize, usize, usize),
    (batch, heads, d): (usize, usize, usize),
    q_tables: &mnav_matcher::RopeTables,
    k_tables: &mnav_matcher::RopeTables,
    scale: f32,
) -> Vec<f32> {
    let (mut q, mut k) = (q.to_vec(), kv.to_vec());
    let (cq, sq) = q_tables.rows();
    let (ck, sk) = k_tables.rows();
    kernels::rope_in_place(&mut q, q_stride, q_offset, heads, d, nq, cq, sq, scale).unwrap();
    kernels::rope_in_place(&mut k, k_stride, k_offset, heads, d, nk, ck, sk, 1.0).unwrap();
    let heads_in = |data, row_stride, offset, tokens| HeadsIn {
        data,
        row_stride,
        offset,
        tokens,
    };
    kernels::attention(
        heads_in(&q, q_stride, q_offset, nq),
        heads_in(&k, k_stride, k_offset, nk),
        heads_in(kv, k_stride, v_offset, nk),
        batch,
        heads,
        d,
    )
    .unwrap()
}

#[test]
fn attention_with_rope_agrees_with_the_cpu_kernels() {
    let nn = nn();
    let rope = mnav_matcher::Rope2d::default();
    let cpu = candle_core::Device::Cpu;
    // Self-attention read in place from qkv rows (the encoder's), 16 heads of 64 on a 6 × 8 grid,
    // two batch items; and cross-attention (the decoders') with keys of another grid, 12 heads of 64,
    // 61 queries (not a multiple of the workgroup's 64) against 35 keys (not of the tile's 16).
    for (grid_q, grid_k, heads, d, batch, cross) in [
        ((6, 8), (6, 8), 16, 64, 2, false),
        ((1, 61), (5, 7), 12, 64, 1, true),
        ((3, 3), (2, 2), 2, 16, 3, true),
    ] {
        let (nq, nk) = (grid_q.0 * grid_q.1, grid_k.0 * grid_k.1);
        let c = heads * d;
        let scale = 1.0 / (d as f32).sqrt();
        let qt = rope
            .tables(&mnav_matcher::rope::grid_positions(grid_q.0, grid_q.1), d, &cpu)
            .unwrap();
        let kt = rope
            .tables(&mnav_matcher::rope::grid_positions(grid_k.0, grid_k.1), d, &cpu)
            .unwrap();
        // Self-attention: one qkv buffer [batch·n, 3c]; cross: q [batch·nq, c], kv [batch·nk, 2c].
        let (q, q_stride, kv, kv_stride, k_offset, v_offset) = if cross {
            (
                values(batch * nq * c, 21),
                c,
                values(batch * nk * 2 * c, 22),
                2 * c,
                0,
                c,
            )
        } else {
            let qkv = values(batch * nq * 3 * c, 23);
            (qkv.clone(), 3 * c, qkv, 3 * c, c, 2 * c)
        };
        let want = cpu_attention(
            (&q, q_stride, 0, nq),
            (&kv, kv_stride, k_offset, v_offset, nk),
            (batch, heads, d),
            &qt,
            &kt,
            scale,
        );
        let (gq, gkv) = (nn.upload(&q).unwrap(), nn.upload(&kv).unwrap());
        let tables = |t: &mnav_matcher::RopeTables| {
            let (c, s) = t.rows();
            (nn.upload(c).unwrap(), nn.upload(s).unwrap())
        };
        let ((qc, qs), (kc, ks)) = (tables(&qt), tables(&kt));
        let out = nn.zeros(batch * nq * c).unwrap();
        let heads_of = |tensor, stride, offset, tokens| Heads {
            tensor,
            stride,
            offset,
            tokens,
        };
        nn.attention(
            (heads_of(&gq, q_stride, 0, nq), Rope { cos: &qc, sin: &qs }),
            (
                heads_of(&gkv, kv_stride, k_offset, nk),
                Rope { cos: &kc, sin: &ks },
            ),
            heads_of(&gkv, kv_stride, v_offset, nk),
            (batch, heads, d),
            scale,
            &out,
        )
        .unwrap();
        let e = error(&nn.read(&out).unwrap(), &want);
        assert!(e <= 1e-5, "{grid_q:?} × {grid_k:?}, {heads} heads of {d}: {e:e}");
    }
    // A head too wide for an invocation is refused.
    let x = nn.zeros(128).unwrap();
    let t = nn.zeros(128).unwrap();
    let h = Heads {
        tensor: &x,
        stride: 128,
        offset: 0,
        tokens: 1,
    };
    let r = Rope { cos: &t, sin: &t };
    let err = nn.attention((h, r), (h, r), h, (1, 1, 128), 1.0, &x).unwrap_err();
    assert!(err.to_string().contains("head dimension"), "{err}");
}

/// The tiny fixture (random weights from the official code), when beside the repository.
fn fixture() -> Option<std::path::PathBuf> {
    let dir =
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/mast3r-tiny");
    if dir.join("model.safetensors").exists() {
        Some(dir)
    } else {
        eprintln!("skipped: the MASt3R fixtures are not beside the repository");
        None
    }
}

/// The fixture's folder, sizes and weights.
fn tiny() -> Option<(
    std::path::PathBuf,
    mnav_matcher::Mast3rConfig,
    mnav_matcher::Mast3rWeights,
)> {
    let dir = fixture()?;
    let weights =
        mnav_matcher::Mast3rWeights::load(dir.join("model.safetensors"), &candle_core::Device::Cpu).unwrap();
    Some((dir, mnav_matcher::Mast3rConfig::tiny_fixture(), weights))
}

#[test]
fn the_encoder_on_the_gpu_gives_the_official_encodings() {
    let Some((dir, config, weights)) = tiny() else {
        return;
    };
    let cpu = candle_core::Device::Cpu;
    let encoder = mnav_gpu::mast3r::GpuEncoder::load(nn(), &config, &weights).unwrap();
    let backbone = mnav_matcher::Mast3rBackbone::load(&config, &weights).unwrap();
    let load = |name: &str| {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        candle_core::safetensors::load_buffer(&bytes, &cpu).unwrap()
    };
    let inputs = load("inputs.safetensors");
    let expected = load("intermediates_pair1_fwd12.safetensors");
    let floats = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let max_abs = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    };
    for (k, view) in ["pair1.view1.img", "pair1.view2.img"].iter().enumerate() {
        let img = &inputs[*view];
        let ours = encoder.encode(img).unwrap();
        let theirs = expected["enc_norm"].narrow(0, k, 1).unwrap();
        let cpu_path = backbone.encode(img).unwrap();
        assert_eq!(ours.grid, cpu_path.grid);
        let (e_official, e_cpu) = (
            max_abs(&floats(&ours.tokens), &floats(&theirs)),
            max_abs(&floats(&ours.tokens), &floats(&cpu_path.tokens)),
        );
        eprintln!("{view}: max-abs {e_official:.2e} to the official enc_norm, {e_cpu:.2e} to the CPU path");
        // The CPU path's tolerance to the official numbers (README §6 of the fixtures).
        assert!(
            e_official <= 1e-4 && e_cpu <= 1e-4,
            "{view}: {e_official:e} / {e_cpu:e}"
        );
    }
    // Both views as one batch: the same tokens.
    let both =
        candle_core::Tensor::cat(&[&inputs["pair1.view1.img"], &inputs["pair1.view2.img"]], 0).unwrap();
    let batched = encoder.encode(&both).unwrap();
    assert!(max_abs(&floats(&batched.tokens), &floats(&expected["enc_norm"])) <= 1e-4);
}

#[test]
fn the_decoders_on_the_gpu_give_the_official_layers() {
    let Some((dir, config, weights)) = tiny() else {
        return;
    };
    let cpu = candle_core::Device::Cpu;
    let encoder = mnav_gpu::mast3r::GpuEncoder::load(nn(), &config, &weights).unwrap();
    let decoder = mnav_gpu::mast3r::GpuDecoder::load(nn(), &config, &weights).unwrap();
    let backbone = mnav_matcher::Mast3rBackbone::load(&config, &weights).unwrap();
    let bytes = |name: &str| std::fs::read(dir.join(name)).unwrap();
    let inputs = candle_core::safetensors::load_buffer(&bytes("inputs.safetensors"), &cpu).unwrap();
    let expected =
        candle_core::safetensors::load_buffer(&bytes("intermediates_pair1_fwd12.safetensors"), &cpu).unwrap();
    let max_abs = |a: &candle_core::Tensor, b: &candle_core::Tensor| {
        let (a, b) = (
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        assert_eq!(a.len(), b.len());
        a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    };
    let e1 = encoder.encode(&inputs["pair1.view1.img"]).unwrap();
    let e2 = encoder.encode(&inputs["pair1.view2.img"]).unwrap();
    let (g1, g2) = decoder.decode(&e1, &e2).unwrap();
    let (c1, c2) = backbone.decode(&e1, &e2).unwrap();
    let depth = config.dec_depth;
    assert_eq!((g1.hidden.len(), g2.hidden.len()), (depth + 1, depth + 1));
    let mut worst: f32 = 0.0;
    for i in 1..=depth {
        let (want1, want2) = if i == depth {
            (
                expected["dec_norm.view1"].clone(),
                expected["dec_norm.view2"].clone(),
            )
        } else {
            (
                expected[&format!("dec_blocks.{}", i - 1)].clone(),
                expected[&format!("dec_blocks2.{}", i - 1)].clone(),
            )
        };
        for (got, want, cpu_path) in [
            (&g1.hidden[i], &want1, &c1.hidden[i]),
            (&g2.hidden[i], &want2, &c2.hidden[i]),
        ] {
            let (official, ours) = (max_abs(got, want), max_abs(got, cpu_path));
            worst = worst.max(official).max(ours);
            assert!(
                official <= 1e-4 && ours <= 1e-4,
                "layer {i}: {official:e} / {ours:e}"
            );
        }
    }
    eprintln!("decoders: worst max-abs {worst:.2e} to the official layers and the CPU path");
    // Reading back fewer layers changes nothing else: view 1's every layer, view 2's two ends.
    let (f1, f2) = decoder.decode_first(&e1, &e2).unwrap();
    assert_eq!((f1.hidden.len(), f2.hidden.len()), (depth + 1, 2));
    for (got, want) in f1
        .hidden
        .iter()
        .zip(&g1.hidden)
        .chain(f2.hidden.iter().zip([&g2.hidden[0], &g2.hidden[depth]]))
    {
        assert_eq!(max_abs(got, want), 0.0);
    }
    assert_eq!((g1.grid, g2.grid), (c1.grid, c2.grid));
    assert_eq!(
        max_abs(
            &g1.positions.to_dtype(candle_core::DType::F32).unwrap(),
            &c1.positions.to_dtype(candle_core::DType::F32).unwrap()
        ),
        0.0
    );
}

/// What the navigation loop needs of a pair, all on the GPU: encoder, decoders, both heads'
/// local-feature MLPs; the descriptors are the official ones, and so are the matches.
#[test]
fn a_pairs_descriptors_on_the_gpu_are_the_official_ones() {
    let Some((dir, config, weights)) = tiny() else {
        return;
    };
    let cpu = candle_core::Device::Cpu;
    let encoder = mnav_gpu::mast3r::GpuEncoder::load(nn(), &config, &weights).unwrap();
    let decoder = mnav_gpu::mast3r::GpuDecoder::load(nn(), &config, &weights).unwrap();
    let head = mnav_matcher::HeadConfig::tiny_fixture();
    let heads = [1, 2].map(|k| mnav_gpu::mast3r::GpuLocalFeatures::load(nn(), &head, &weights, k).unwrap());
    let bytes = |name: &str| std::fs::read(dir.join(name)).unwrap();
    let inputs = candle_core::safetensors::load_buffer(&bytes("inputs.safetensors"), &cpu).unwrap();
    let outputs = candle_core::safetensors::load_buffer(&bytes("outputs_pair1.safetensors"), &cpu).unwrap();
    let e1 = encoder.encode(&inputs["pair1.view1.img"]).unwrap();
    let e2 = encoder.encode(&inputs["pair1.view2.img"]).unwrap();
    let (v1, v2) = decoder.decode(&e1, &e2).unwrap();
    let (d1, d2) = (
        heads[0].descriptors(&v1, 0).unwrap(),
        heads[1].descriptors(&v2, 0).unwrap(),
    );
    let worst = |ours: &[f32], key: &str| {
        let theirs = outputs[key].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(ours.len(), theirs.len(), "{key}");
        ours.iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    };
    for (ours, key) in [
        (&d1.desc, "fwd12.view1.desc"),
        (&d1.desc_conf, "fwd12.view1.desc_conf"),
        (&d2.desc, "fwd12.view2.desc"),
        (&d2.desc_conf, "fwd12.view2.desc_conf"),
    ] {
        let e = worst(ours, key);
        assert!(e <= 5e-5, "{key}: max-abs {e:e}");
    }
    // Matched as the CPU path matches them: the official matches.
    fn desc(d: &mnav_matcher::HeadDescriptors) -> mnav_matcher::DescMap<'_> {
        mnav_matcher::DescMap::new(d.height, d.width, d.desc_dim, &d.desc).unwrap()
    }
    let (shared, official) = official_matches_found(&dir, &desc(&d1), &desc(&d2));
    assert!(
        shared * 100 >= official * 99,
        "{shared} of {official} official matches"
    );
}

/// How many of the official matches of the fixture's first pair (`pair1.readme_dot_s8`) the
/// reciprocal search over these descriptors finds, and how many there are.
fn official_matches_found(
    dir: &std::path::Path,
    view1: &mnav_matcher::DescMap,
    view2: &mnav_matcher::DescMap,
) -> (usize, usize) {
    let found =
        mnav_matcher::fast_reciprocal_nns(view1, view2, &mnav_matcher::MatchOptions::default()).unwrap();
    let bytes = std::fs::read(dir.join("matches.safetensors")).unwrap();
    let official = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu).unwrap();
    let xy1 = official["pair1.readme_dot_s8.xy_view1"].to_vec2::<i64>().unwrap();
    let xy2 = official["pair1.readme_dot_s8.xy_view2"].to_vec2::<i64>().unwrap();
    let theirs: std::collections::HashSet<[usize; 4]> = xy1
        .iter()
        .zip(&xy2)
        .map(|(p, q)| [p[0] as usize, p[1] as usize, q[0] as usize, q[1] as usize])
        .collect();
    let shared = found
        .xy1
        .iter()
        .zip(&found.xy2)
        .filter(|(p, q)| theirs.contains(&[p[0], p[1], q[0], q[1]]))
        .count();
    (shared, theirs.len())
}

/// The whole network on the GPU — encoder, both decoders, both heads (DPT and local features) —
/// gives the official outputs of all three fixture pairs (one of two shapes) within the CPU path's
/// tolerances (README §6: pts3d 1e-4, the others 5e-5).
#[test]
fn the_whole_network_on_the_gpu_gives_the_official_outputs() {
    let Some((dir, config, weights)) = tiny() else {
        return;
    };
    let cpu = candle_core::Device::Cpu;
    let encoder = mnav_gpu::mast3r::GpuEncoder::load(nn(), &config, &weights).unwrap();
    let decoder = mnav_gpu::mast3r::GpuDecoder::load(nn(), &config, &weights).unwrap();
    let head = mnav_matcher::HeadConfig::tiny_fixture();
    let [h1, h2] = [1, 2].map(|k| mnav_gpu::mast3r::GpuHead::load(nn(), &head, &weights, k).unwrap());
    for pair in 1..=3 {
        let img = |v: u32| {
            let path = dir.join(format!("images_model_size/pair{pair}_view{v}.png"));
            mnav_matcher::load_image(&path, 64, &cpu).unwrap()
        };
        let (a, b) = (img(1), img(2));
        let (e1, e2) = (
            encoder.encode(&a.tensor).unwrap(),
            encoder.encode(&b.tensor).unwrap(),
        );
        let (v1, v2) = decoder.decode(&e1, &e2).unwrap();
        let (o1, o2) = (h1.forward(&v1, 0).unwrap(), h2.forward(&v2, 0).unwrap());
        let file = std::fs::read(dir.join(format!("outputs_pair{pair}.safetensors"))).unwrap();
        let expected = candle_core::safetensors::load_buffer(&file, &cpu).unwrap();
        let check = |ours: &[f32], key: &str, tolerance: f32| {
            let theirs = expected[key].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(ours.len(), theirs.len(), "pair {pair} {key}");
            let e = ours
                .iter()
                .zip(&theirs)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(e <= tolerance, "pair {pair} {key}: max-abs {e:e}");
        };
        check(&o1.pts3d, "fwd12.view1.pts3d", 1e-4);
        check(&o1.conf, "fwd12.view1.conf", 5e-5);
        check(&o1.desc, "fwd12.view1.desc", 5e-5);
        check(&o1.desc_conf, "fwd12.view1.desc_conf", 5e-5);
        check(&o2.pts3d, "fwd12.view2.pts3d_in_other_view", 1e-4);
        check(&o2.conf, "fwd12.view2.conf", 5e-5);
        check(&o2.desc, "fwd12.view2.desc", 5e-5);
        check(&o2.desc_conf, "fwd12.view2.desc_conf", 5e-5);
    }
}

#[test]
fn convolutions_and_map_kernels_agree_with_the_cpu() {
    use candle_core::{Device, Tensor};
    let nn = nn();
    let cpu = Device::Cpu;
    // (h, w, c_in, c_out, k, stride, pad): the DPT's 3×3 same, its stride-2 3×3 and 1×1, ragged.
    for (h, w, ci, co, k, stride, pad, seed) in [
        (7, 9, 5, 70, 3, 1, 1, 1u64),
        (12, 16, 64, 64, 3, 2, 1, 2),
        (5, 3, 48, 8, 1, 1, 0, 3),
    ] {
        let x = values(h * w * ci, seed);
        let weight = values(co * ci * k * k, seed + 1);
        let bias = values(co, seed + 2);
        // Reference: candle's NCHW convolution of the ReLU'd input.
        let nchw = Tensor::from_vec(x.clone(), (1, h, w, ci), &cpu)
            .unwrap()
            .relu()
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap()
            .contiguous()
            .unwrap();
        let wt = Tensor::from_vec(weight.clone(), (co, ci, k, k), &cpu).unwrap();
        let want = nchw
            .conv2d(&wt, pad, stride, 1, 1)
            .unwrap()
            .broadcast_add(&Tensor::from_vec(bias.clone(), (1, co, 1, 1), &cpu).unwrap())
            .unwrap();
        let (_, _, ho, wo) = want.dims4().unwrap();
        let residual = values(ho * wo * co, seed + 3);
        let want: Vec<f32> = want
            .permute((0, 2, 3, 1))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(&residual)
            .map(|(a, r)| a + r)
            .collect();
        let reordered = wt
            .permute((0, 2, 3, 1))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let out = nn.zeros(ho * wo * co).unwrap();
        let got_hw = nn
            .conv2d(
                (&nn.upload(&x).unwrap(), h, w, ci),
                &nn.upload(&reordered).unwrap(),
                Some(&nn.upload(&bias).unwrap()),
                (co, k, stride, pad),
                true,
                Some(&nn.upload(&residual).unwrap()),
                &out,
            )
            .unwrap();
        assert_eq!(got_hw, (ho, wo));
        let e = error(&nn.read(&out).unwrap(), &want);
        assert!(e <= 1e-5, "{h}×{w}×{ci} → {co}, {k}×{k}/{stride}: {e:e}");
    }
    // ×2 upsampling with aligned corners, as the CPU path's.
    let (h, w, c) = (5, 7, 3);
    let x = values(h * w * c, 9);
    let want =
        mnav_matcher::nhwc::upsample2_align_corners(&Tensor::from_vec(x.clone(), (h, w, c), &cpu).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
    let out = nn.zeros(4 * h * w * c).unwrap();
    nn.upsample2((&nn.upload(&x).unwrap(), h, w, c), &out).unwrap();
    assert!(error(&nn.read(&out).unwrap(), &want) <= 1e-6);
    // Crop and depth to space are data movement: exact.
    let gx = nn.upload(&x).unwrap();
    let cropped = nn.zeros(3 * 4 * c).unwrap();
    nn.crop((&gx, h, w, c), (3, 4), &cropped).unwrap();
    let want: Vec<f32> = (0..3).flat_map(|y| x[y * w * c..][..4 * c].to_vec()).collect();
    assert_eq!(nn.read(&cropped).unwrap(), want);
    let (f, cc) = (2, 2);
    let deep = values(3 * 2 * f * f * cc, 10);
    let spread = nn.zeros(deep.len()).unwrap();
    nn.depth_to_space((&nn.upload(&deep).unwrap(), 3, 2, cc), f, &spread)
        .unwrap();
    let got = nn.read(&spread).unwrap();
    for (y, x, i, j, ch) in [(0, 0, 0, 0, 0), (2, 1, 1, 0, 1), (1, 0, 1, 1, 0)] {
        let want = deep[(y * 2 + x) * f * f * cc + (i * f + j) * cc + ch];
        assert_eq!(got[((f * y + i) * (f * 2) + f * x + j) * cc + ch], want);
    }
}

/// f16 weights (where the device has `shader-f16`, which lavapipe has): the product is the CPU's
/// over the same rounded weights, to f32 summation order.
#[test]
fn linear_layers_over_f16_weights_agree_with_the_rounded_product() {
    let gpu = GpuCompute::new(AdapterChoice::Software).unwrap();
    assert!(gpu.has_f16(), "lavapipe offers shader-f16");
    let half = GpuNn::with_weights(Arc::new(gpu), mnav_gpu::nn::WeightStorage::F16).unwrap();
    for (m, n, k, seed) in [(77, 96, 50, 1), (1, 7, 3, 2), (33, 257, 1024, 3)] {
        let (x, w, b) = (
            values(m * k, seed),
            values(n * k, seed + 10),
            values(n, seed + 20),
        );
        let rounded: Vec<f32> = w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
        let mut want = vec![0f32; m * n];
        kernels::matmul(
            MatMut::row_major(&mut want, m, n).unwrap(),
            MatRef::row_major(&x, m, k).unwrap(),
            MatRef::row_major(&rounded, n, k).unwrap().t(),
            false,
            Threads::One,
        )
        .unwrap();
        kernels::add_bias_rows(&mut want, &b);
        let out = half.zeros(m * n).unwrap();
        let gw = half.upload_weights(&w).unwrap();
        half.linear(
            &half.upload(&x).unwrap(),
            m,
            &gw,
            Some(&half.upload(&b).unwrap()),
            (n, k),
            &out,
            false,
        )
        .unwrap();
        let e = error(&half.read(&out).unwrap(), &want);
        assert!(e <= 2e-6 * (k as f32).sqrt(), "{m}×{n}×{k}: {e:e}");
        // f16 values are not read where f32 are.
        assert!(half.read(&gw).is_err());
        assert!(half.gelu(&gw).is_err() && half.add(&gw, &out).is_err());
    }
}

/// The whole network with its linear layers' weights in f16 (what `serve --mast3r-device wgpu`
/// uses on a real GPU with shader-f16): outputs within the tolerances below of the official ones
/// on all three pairs, and the official matches kept.
#[test]
fn the_whole_network_over_f16_weights_stays_near_the_official_outputs() {
    let Some((dir, config, weights)) = tiny() else {
        return;
    };
    let cpu = candle_core::Device::Cpu;
    let gpu = Arc::new(GpuCompute::new(AdapterChoice::Software).unwrap());
    let model =
        mnav_gpu::mast3r::GpuMast3r::load(gpu, &config, &weights, mnav_gpu::nn::WeightStorage::F16).unwrap();
    let mut worst = std::collections::BTreeMap::new();
    for pair in 1..=3 {
        let img = |v: u32| {
            let path = dir.join(format!("images_model_size/pair{pair}_view{v}.png"));
            mnav_matcher::load_image(&path, 64, &cpu).unwrap()
        };
        let out = model.infer(&img(1).tensor, &img(2).tensor).unwrap();
        let file = std::fs::read(dir.join(format!("outputs_pair{pair}.safetensors"))).unwrap();
        let expected = candle_core::safetensors::load_buffer(&file, &cpu).unwrap();
        for (ours, key) in [
            (&out.view1.pts3d, "fwd12.view1.pts3d"),
            (&out.view1.conf, "fwd12.view1.conf"),
            (&out.view1.desc, "fwd12.view1.desc"),
            (&out.view2.pts3d, "fwd12.view2.pts3d_in_other_view"),
            (&out.view2.conf, "fwd12.view2.conf"),
            (&out.view2.desc, "fwd12.view2.desc"),
        ] {
            let theirs = expected[key].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let e = error(ours, &theirs);
            let w = worst.entry(key).or_insert(0f32);
            *w = w.max(e);
        }
    }
    eprintln!("f16 weights, worst |ours − official| / (1 + |official|): {worst:?}");
    for (key, e) in &worst {
        let tolerance = if key.contains("pts3d") {
            F16_POINTS
        } else {
            F16_OTHERS
        };
        assert!(*e <= tolerance, "{key}: {e:e}");
    }
    // The descriptors still give the official matches.
    let out = model
        .infer(
            &mnav_matcher::load_image(&dir.join("images_model_size/pair1_view1.png"), 64, &cpu)
                .unwrap()
                .tensor,
            &mnav_matcher::load_image(&dir.join("images_model_size/pair1_view2.png"), 64, &cpu)
                .unwrap()
                .tensor,
        )
        .unwrap();
    fn desc(o: &mnav_matcher::HeadOutput) -> mnav_matcher::DescMap<'_> {
        mnav_matcher::DescMap::new(o.height, o.width, o.desc_dim, &o.desc).unwrap()
    }
    let (shared, official) = official_matches_found(&dir, &desc(&out.view1), &desc(&out.view2));
    eprintln!("f16 weights: {shared} of {official} official matches");
    assert!(shared * 100 >= official * 99, "{shared} of {official}");
}

/// Tolerances of f16 weights, relative to 1 + |official value|: each weight is rounded by up to
/// 2⁻¹¹ (4.9e-4) of itself and the fixture's ~40 layers compound that; measured 2026-12-24 on
/// lavapipe: pts3d 1.6e-3, descriptors 7.6e-4, confidences 2.1e-4 — twice that is allowed.
const F16_POINTS: f32 = 3.2e-3;
const F16_OTHERS: f32 = 1.6e-3;
