//! Checkpoint loading errors, the `layer_rn` alias rule, configuration and RoPE2D.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::fixture_dir;

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use mnav_matcher::{
    Mast3rBackbone, Mast3rConfig, Mast3rWeights, MatcherError, OFFICIAL_CHECKPOINT_FILE, Rope2d,
    layer_rn_alias,
};

#[test]
fn missing_checkpoint_names_official_file() {
    let path = PathBuf::from("/nonexistent/dir").join(OFFICIAL_CHECKPOINT_FILE);
    let err = Mast3rWeights::load(&path, &Device::Cpu).unwrap_err();
    assert!(matches!(err, MatcherError::CheckpointNotFound { .. }));
    let msg = err.to_string();
    eprintln!("{msg}");
    assert!(msg.contains("MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth"));
    assert!(msg.contains("naver/mast3r"));
    assert!(msg.contains("naver/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric"));
    assert!(msg.contains("/nonexistent/dir"));

    let st = PathBuf::from("/nonexistent/dir/model.safetensors");
    let msg = Mast3rWeights::load(&st, &Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("model.safetensors"));
    assert!(msg.contains(OFFICIAL_CHECKPOINT_FILE));
}

#[test]
fn layer_rn_alias_both_directions() {
    let a = "downstream_head1.dpt.scratch.layer_rn.0.weight";
    let b = "downstream_head1.dpt.scratch.layer1_rn.weight";
    assert_eq!(layer_rn_alias(a).as_deref(), Some(b));
    assert_eq!(layer_rn_alias(b).as_deref(), Some(a));
    assert_eq!(
        layer_rn_alias("downstream_head2.dpt.scratch.layer_rn.3.weight").as_deref(),
        Some("downstream_head2.dpt.scratch.layer4_rn.weight")
    );
    assert_eq!(
        layer_rn_alias("downstream_head2.dpt.scratch.layer4_rn.weight").as_deref(),
        Some("downstream_head2.dpt.scratch.layer_rn.3.weight")
    );
    assert_eq!(
        layer_rn_alias("downstream_head1.dpt.scratch.layer_rn.4.weight"),
        None
    );
    assert_eq!(
        layer_rn_alias("downstream_head1.dpt.scratch.refinenet1.out_conv.weight"),
        None
    );
    assert_eq!(layer_rn_alias("enc_norm.weight"), None);

    let Some(dir) = fixture_dir() else {
        return;
    };
    let w = Mast3rWeights::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(w.len(), 373);
    let stored = w.get(b).unwrap();
    let via_alias = w.get(a).unwrap();
    assert_eq!(stored.dims(), &[32, 8, 3, 3]);
    assert_eq!(
        stored.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        via_alias.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
    let vb = w.var_builder();
    assert!(vb.contains_tensor(a) && vb.contains_tensor(b));
    let err = w.get("no.such.tensor").unwrap_err();
    assert!(matches!(err, MatcherError::MissingTensor { .. }));
    assert!(err.to_string().contains("no.such.tensor"));
}

#[test]
fn wrong_shape_and_missing_tensor_are_named() {
    let Some(dir) = fixture_dir() else {
        return;
    };
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let mut map: HashMap<String, Tensor> =
        candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    map.insert(
        "enc_blocks.1.attn.qkv.weight".into(),
        Tensor::zeros((191, 64), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let w = Mast3rWeights::from_tensors(map.clone(), &Device::Cpu).unwrap();
    let err = Mast3rBackbone::load(&Mast3rConfig::tiny_fixture(), &w).unwrap_err();
    let msg = err.to_string();
    eprintln!("{msg}");
    match &err {
        MatcherError::ShapeMismatch {
            name,
            expected,
            found,
        } => {
            assert_eq!(name, "enc_blocks.1.attn.qkv.weight");
            assert_eq!(expected, &[192, 64]);
            assert_eq!(found, &[191, 64]);
        }
        other => panic!("unexpected error {other:?}"),
    }
    assert!(msg.contains("enc_blocks.1.attn.qkv.weight") && msg.contains("192") && msg.contains("191"));

    // A full-size config against tiny weights fails on the first tensor with a named shape error.
    let w_ok = Mast3rWeights::from_tensors(
        candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap(),
        &Device::Cpu,
    )
    .unwrap();
    let err = Mast3rBackbone::load(&Mast3rConfig::default(), &w_ok).unwrap_err();
    assert!(err.to_string().contains("patch_embed.proj.weight"), "{err}");

    // With a tensor also missing further on, the first problem in load order is reported.
    map.remove("dec_blocks2.3.norm_y.bias");
    let w = Mast3rWeights::from_tensors(map, &Device::Cpu).unwrap();
    let err = Mast3rBackbone::load(&Mast3rConfig::tiny_fixture(), &w).unwrap_err();
    assert!(err.to_string().contains("enc_blocks.1.attn.qkv.weight"));
}

#[test]
fn missing_tensor_is_named() {
    let Some(dir) = fixture_dir() else {
        return;
    };
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let mut map = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    map.remove("dec_blocks2.3.norm_y.bias");
    let w = Mast3rWeights::from_tensors(map, &Device::Cpu).unwrap();
    let err = Mast3rBackbone::load(&Mast3rConfig::tiny_fixture(), &w).unwrap_err();
    assert!(matches!(err, MatcherError::MissingTensor { .. }));
    assert!(err.to_string().contains("dec_blocks2.3.norm_y.bias"), "{err}");
}

#[test]
fn config_defaults_and_json() {
    let full = Mast3rConfig::default();
    assert_eq!(full.dpt_hooks(), [0, 6, 9, 12]);
    assert_eq!(full.dim_tokens(), [1024, 768, 768, 768]);
    assert_eq!(full.local_feat_hidden_dim(), 7168);
    assert_eq!(full.local_feat_out_dim(), 6400);
    assert_eq!(full.enc_head_dim(), 64);
    assert_eq!(full.enc_mlp_hidden(), 4096);
    full.validate().unwrap();

    let tiny = Mast3rConfig::tiny_fixture();
    assert_eq!(tiny.dpt_hooks(), [0, 2, 3, 4]);
    assert_eq!(tiny.dim_tokens(), [64, 48, 48, 48]);
    assert_eq!(tiny.local_feat_in_dim(), 112);
    assert_eq!(tiny.local_feat_hidden_dim(), 168);
    assert_eq!(tiny.enc_head_dim(), 16);
    assert_eq!(tiny.dec_head_dim(), 16);
    assert_eq!(tiny.rope_base, 100.0);
    assert_eq!(tiny.layernorm_eps, 1e-6);
    assert_eq!(tiny.desc_dim, 24);

    let json = r#"{ "enc_embed_dim": 64, "enc_depth": 3, "enc_num_heads": 4,
        "dec_embed_dim": 48, "dec_depth": 4, "dec_num_heads": 3,
        "dpt_feature_dim": 32, "dpt_last_dim": 16, "dpt_layer_dims": [8, 16, 32, 64],
        "local_feat_hidden_dim_factor": 1.5 }"#;
    assert_eq!(Mast3rConfig::from_json(json).unwrap(), tiny);
    let round = serde_json::to_string(&full).unwrap();
    assert_eq!(Mast3rConfig::from_json(&round).unwrap(), full);
    assert!(Mast3rConfig::from_json(r#"{"enc_num_heads": 5}"#).is_err());
    assert!(Mast3rConfig::from_json(r#"{"no_such_field": 1}"#).is_err());

    // The fixture's config.json derived sizes agree with the helpers.
    let Some(dir) = fixture_dir() else {
        return;
    };
    // config.json holds Python's `Infinity` / `-Infinity` (depth/conf modes), not valid JSON.
    let text = std::fs::read_to_string(dir.join("config.json"))
        .unwrap()
        .replace("-Infinity", "null")
        .replace("Infinity", "null");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let d = &v["derived"];
    let hooks: Vec<usize> = serde_json::from_value(d["dpt_hooks"].clone()).unwrap();
    assert_eq!(hooks, tiny.dpt_hooks().to_vec());
    let dims: Vec<usize> = serde_json::from_value(d["dpt_dim_tokens"].clone()).unwrap();
    assert_eq!(dims, tiny.dim_tokens().to_vec());
    assert_eq!(d["local_feat_hidden_dim"].as_u64(), Some(168));
    assert_eq!(d["local_feat_out_dim"].as_u64(), Some(6400));
    let k = &v["constructor_kwargs"];
    assert_eq!(k["enc_embed_dim"].as_u64(), Some(64));
    assert_eq!(k["dec_depth"].as_u64(), Some(4));
}

#[test]
fn rope2d_matches_formula() {
    let rope = Rope2d::new(100.0, 1.0);
    let d = 8;
    let pos = [(0usize, 0usize), (2, 3), (5, 1)];
    let tables = rope.tables(&pos, d, &Device::Cpu).unwrap();
    let data: Vec<f32> = (0..pos.len() * d).map(|i| (i as f32 * 0.37).sin()).collect();
    let x = Tensor::from_vec(data.clone(), (1, 1, pos.len(), d), &Device::Cpu).unwrap();
    let got = rope
        .apply(&x, &tables)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let h = d / 2;
    for (t, &(y, xx)) in pos.iter().enumerate() {
        for half in 0..2 {
            let p = if half == 0 { y } else { xx } as f64;
            for i in 0..h / 2 {
                let a = p * 100f64.powf(-2.0 * i as f64 / h as f64);
                let (s, c) = a.sin_cos();
                let lo = t * d + half * h + i;
                let hi = lo + h / 2;
                let (u, v) = (data[lo] as f64, data[hi] as f64);
                assert!((got[lo] as f64 - (u * c - v * s)).abs() < 1e-6);
                assert!((got[hi] as f64 - (v * c + u * s)).abs() < 1e-6);
            }
        }
    }
    assert!(rope.tables(&pos, 6, &Device::Cpu).is_err());
}

/// Backbone tensors (name, shape) from a keys TSV: everything except the heads and `mask_token`.
fn backbone_rows(tsv: &str) -> Vec<(String, Vec<usize>)> {
    let mut rows: Vec<(String, Vec<usize>)> = tsv
        .lines()
        .skip(1)
        .filter_map(|line| {
            let mut cols = line.split('\t');
            let name = cols.next()?.to_string();
            let shape = cols.next()?.split('x').map(|d| d.parse().unwrap()).collect();
            Some((name, shape))
        })
        .filter(|(n, _)| !n.starts_with("downstream_head") && n != "mask_token")
        .collect();
    rows.sort();
    rows
}

#[test]
fn expected_tensors_match_official_key_lists() {
    let tiny = Mast3rConfig::tiny_fixture();
    let full = Mast3rConfig::default();
    let mut tiny_list = Mast3rBackbone::expected_tensors(&tiny);
    let mut full_list = Mast3rBackbone::expected_tensors(&full);
    tiny_list.sort();
    full_list.sort();
    // Parameter counts: README §7 (encoder blocks 302.3M, each decoder 113.4M).
    let count = |l: &[(String, Vec<usize>)], prefix: &str| -> usize {
        l.iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    };
    assert_eq!(count(&full_list, "enc_blocks.") / 100_000, 3023);
    assert_eq!(count(&full_list, "dec_blocks.") / 100_000, 1134);
    assert_eq!(count(&full_list, "dec_blocks2.") / 100_000, 1134);

    let Some(dir) = fixture_dir() else {
        return;
    };
    let tiny_tsv = std::fs::read_to_string(dir.join("tiny_keys.tsv")).unwrap();
    let full_tsv = std::fs::read_to_string(dir.join("full_size_keys.tsv")).unwrap();
    assert_eq!(tiny_list, backbone_rows(&tiny_tsv));
    assert_eq!(full_list, backbone_rows(&full_tsv));

    // The loader reads exactly the listed tensors: a map with only those loads.
    let w = Mast3rWeights::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let only: HashMap<String, Tensor> = tiny_list
        .iter()
        .map(|(n, _)| (n.clone(), w.get(n).unwrap()))
        .collect();
    let w = Mast3rWeights::from_tensors(only, &Device::Cpu).unwrap();
    Mast3rBackbone::load(&tiny, &w).unwrap();
}
