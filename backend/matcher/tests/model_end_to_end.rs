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

#[test]
fn mast3r_is_a_matcher() {
    use mnav_core::Matcher;
    let Some(dir) = fixtures() else { return };
    let json = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let config = config_from_json(&json).unwrap();
    let model = Mast3r::load(&dir.join("model.safetensors"), Some(&config), &Device::Cpu).unwrap();
    let mut matcher = mnav_matcher::Mast3rMatcher {
        model,
        options: mnav_matcher::MatchOptions::default(),
        search: None,
    };
    let img = |v: u32| {
        load_image(
            &dir.join(format!("images_model_size/pair1_view{v}.png")),
            64,
            &Device::Cpu,
        )
        .unwrap()
    };
    let (a, b) = (img(1), img(2));
    let geometry = matcher.geometry(&a).unwrap();
    assert_eq!((geometry.pointmap.width(), geometry.pointmap.height()), (64, 48));
    assert_eq!(geometry.confidence.len(), 64 * 48);
    assert!(geometry.confidence.iter().all(|&c| c >= 1.0));
    let pair = matcher.correspondences(&a, &b).unwrap();
    let official = common::load_safetensors(&dir.join("matches.safetensors"));
    let xy1 = official["pair1.readme_dot_s8.xy_view1"].to_vec2::<i64>().unwrap();
    let xy2 = official["pair1.readme_dot_s8.xy_view2"].to_vec2::<i64>().unwrap();
    let theirs: std::collections::HashSet<(u32, u32, u32, u32)> = xy1
        .iter()
        .zip(&xy2)
        .map(|(p, q)| (p[0] as u32, p[1] as u32, q[0] as u32, q[1] as u32))
        .collect();
    let ours: std::collections::HashSet<(u32, u32, u32, u32)> =
        pair.matches.iter().map(|(p, q)| (p.x, p.y, q.x, q.y)).collect();
    let common_count = ours.intersection(&theirs).count();
    assert!(
        common_count as f64 >= 0.99 * theirs.len() as f64,
        "{common_count} of {}",
        theirs.len()
    );

    // A search that fails (a GPU lost mid-run) hands the pair to the CPU search: same matches.
    struct BrokenSearch;
    impl mnav_matcher::DescriptorSearch for BrokenSearch {
        fn prepare<'a>(
            &'a self,
            _targets: &mnav_matcher::DescMap<'a>,
        ) -> Result<Box<dyn mnav_matcher::PreparedSearch + 'a>, mnav_matcher::MatchError> {
            Err(mnav_matcher::MatchError::Search("device lost".into()))
        }
    }
    matcher.search = Some(std::sync::Arc::new(BrokenSearch));
    let again = matcher.correspondences(&a, &b).unwrap();
    assert_eq!(again.matches, pair.matches);
}

/// The navigation loop's split work (each image encoded once, pairs decoded in one batch, heads
/// computing only descriptors) gives the whole network's outputs.
#[test]
fn encoded_views_batched_pairs_and_descriptor_heads_give_the_networks_outputs() {
    let Some(dir) = fixtures() else { return };
    let json = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let config = config_from_json(&json).unwrap();
    let model = Mast3r::load(&dir.join("model.safetensors"), Some(&config), &Device::Cpu).unwrap();
    let img = |pair: u32, v: u32| {
        load_image(
            &dir.join(format!("images_model_size/pair{pair}_view{v}.png")),
            64,
            &Device::Cpu,
        )
        .unwrap()
    };
    let query = img(1, 1);
    // The landscape images (64 × 48), the query itself among them.
    let others = [img(1, 2), img(3, 1), img(1, 1)];
    let max_abs = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    };
    let encoded = model.encode(&query.tensor).unwrap();
    let whole = model.infer(&query.tensor, &query.tensor).unwrap();
    let own = model.self_geometry(&encoded).unwrap();
    // The pair's encodings differ from separate ones by the batching's rounding (the backbone
    // parity test's tolerance).
    assert!(max_abs(&own.pts3d, &whole.view1.pts3d) <= 1e-4);
    assert!(max_abs(&own.conf, &whole.view1.conf) <= 5e-5);
    let encodings: Vec<_> = others.iter().map(|o| model.encode(&o.tensor).unwrap()).collect();
    let refs: Vec<_> = encodings.iter().collect();
    let batched = model.pair_descriptors(&encoded, &refs).unwrap();
    assert_eq!(batched.len(), others.len());
    for (k, other) in others.iter().enumerate() {
        let whole = model.infer(&query.tensor, &other.tensor).unwrap();
        let [d1, d2] = &batched[k];
        assert!(max_abs(&d1.desc, &whole.view1.desc) <= 5e-5, "pair {k} view 1");
        assert!(max_abs(&d2.desc, &whole.view2.desc) <= 5e-5, "pair {k} view 2");
        assert!(max_abs(&d1.desc_conf, &whole.view1.desc_conf) <= 5e-5);
        assert!(max_abs(&d2.desc_conf, &whole.view2.desc_conf) <= 5e-5);
        // A batch of one is the same pair.
        let single = model.pair_descriptors(&encoded, &[&encodings[k]]).unwrap();
        assert!(
            max_abs(&single[0][0].desc, &d1.desc) <= 1e-6 && max_abs(&single[0][1].desc, &d2.desc) <= 1e-6
        );
    }
    // Views of different sizes are not one batch (a portrait one, 48 × 64).
    let portrait = model.encode(&img(2, 1).tensor).unwrap();
    let err = model
        .pair_descriptors(&encoded, &[&encodings[0], &portrait])
        .unwrap_err();
    assert!(err.to_string().contains("one size"), "{err}");
}

/// A map stores each frame's encoding in f16: read back, it decodes to the same matches.
#[test]
fn encodings_stored_in_f16_read_back_and_match_alike() {
    use mnav_matcher::EncodedView;
    let Some(dir) = fixtures() else { return };
    let json = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let config = config_from_json(&json).unwrap();
    let model = Mast3r::load(&dir.join("model.safetensors"), Some(&config), &Device::Cpu).unwrap();
    let matcher = mnav_matcher::Mast3rMatcher {
        model,
        options: mnav_matcher::MatchOptions::default(),
        search: None,
    };
    let img = |name: &str| load_image(&dir.join("images_model_size").join(name), 64, &Device::Cpu).unwrap();
    let (query, map) = (img("pair1_view1.png"), img("pair1_view2.png"));
    let query = matcher.model.encode(&query.tensor).unwrap();
    let encoded = matcher.model.encode(&map.tensor).unwrap();
    let bytes = encoded.to_f16_safetensors().unwrap();
    let read = EncodedView::from_safetensors(&bytes, &Device::Cpu).unwrap();
    assert_eq!(read.grid, encoded.grid);
    let (a, b) = (
        encoded.tokens.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        read.tokens.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    assert_eq!(a.len(), b.len());
    assert!(
        a.iter()
            .zip(&b)
            .all(|(x, y)| (x - y).abs() <= x.abs() * 2f32.powi(-11) + 1e-7)
    );
    let pair = |e: &EncodedView| {
        let [d] = <[_; 1]>::try_from(matcher.model.pair_descriptors(&query, &[e]).unwrap()).unwrap();
        matcher.match_descriptors(&d).unwrap().matches
    };
    let (exact, stored) = (pair(&encoded), pair(&read));
    let exact_set: std::collections::HashSet<_> = exact.iter().collect();
    let shared = stored.iter().filter(|m| exact_set.contains(m)).count();
    assert!(
        !exact.is_empty() && shared * 100 >= exact.len() * 99,
        "{shared} of {}",
        exact.len()
    );
    // Other bytes are refused with a reason.
    assert!(EncodedView::from_safetensors(b"not safetensors", &Device::Cpu).is_err());
    let mut wrong = std::collections::HashMap::new();
    wrong.insert("tokens".to_string(), encoded.tokens.clone());
    let only_tokens = safetensors::serialize(wrong.iter().map(|(k, v)| (k.as_str(), v)), None).unwrap();
    let err = EncodedView::from_safetensors(&only_tokens, &Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("no grid"), "{err}");
}
