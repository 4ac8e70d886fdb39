//! Image files in, network outputs out: preprocessing, sizes from the fixture's config.json, the
//! whole network, against the official outputs (README §6 tolerances).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::fixture_dir as fixtures;

use candle_core::Device;
use mnav_matcher::{Mast3r, Mast3rConfig, Mast3rWeights, config_from_json, infer_config, load_image};

#[test]
fn sizes_come_from_config_json_or_from_the_checkpoint() {
    let Some(dir) = fixtures() else { return };
    let json = std::fs::read_to_string(dir.join("config.json")).unwrap();
    assert_eq!(config_from_json(&json).unwrap(), Mast3rConfig::tiny_fixture());
    let weights = Mast3rWeights::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let inferred = infer_config(&weights).unwrap();
    // Shapes fix every size but the number of attention heads (taken at the released width of 64).
    let expected = Mast3rConfig {
        enc_num_heads: 1,
        dec_num_heads: 1,
        ..Mast3rConfig::tiny_fixture()
    };
    assert_eq!(inferred, expected);
    assert!(config_from_json(r#"{"constructor_kwargs": {"pos_embed": "cosine"}}"#).is_err());
}

#[test]
fn image_files_through_the_network_match_the_official_outputs() {
    let Some(dir) = fixtures() else { return };
    let json = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let config = config_from_json(&json).unwrap();
    let model = Mast3r::load(&dir.join("model.safetensors"), Some(&config), &Device::Cpu).unwrap();
    for pair in 1..=3 {
        let img = |v: u32| {
            load_image(
                &dir.join(format!("images_model_size/pair{pair}_view{v}.png")),
                64,
                &Device::Cpu,
            )
            .unwrap()
        };
        let (a, b) = (img(1), img(2));
        let out = model.infer(&a.tensor, &b.tensor).unwrap();
        let file = std::fs::read(dir.join(format!("outputs_pair{pair}.safetensors"))).unwrap();
        let expected = candle_core::safetensors::load_buffer(&file, &Device::Cpu).unwrap();
        let check = |ours: &[f32], key: &str, tolerance: f32| {
            let theirs = expected[key].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(ours.len(), theirs.len(), "{key}");
            let error = ours
                .iter()
                .zip(&theirs)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(error <= tolerance, "pair {pair} {key}: max-abs {error:e}");
        };
        check(&out.view1.pts3d, "fwd12.view1.pts3d", 1e-4);
        check(&out.view1.conf, "fwd12.view1.conf", 5e-5);
        check(&out.view1.desc, "fwd12.view1.desc", 5e-5);
        check(&out.view1.desc_conf, "fwd12.view1.desc_conf", 5e-5);
        check(&out.view2.pts3d, "fwd12.view2.pts3d_in_other_view", 1e-4);
        check(&out.view2.conf, "fwd12.view2.conf", 5e-5);
        check(&out.view2.desc, "fwd12.view2.desc", 5e-5);
        check(&out.view2.desc_conf, "fwd12.view2.desc_conf", 5e-5);
    }
}
