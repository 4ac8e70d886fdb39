#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Parity of the MASt3R heads against the `mast3r-tiny` fixtures (pair 1, model(view1, view2)).

mod common;
use common::{fixture_dir as fixtures, load_safetensors as load, max_abs, max_abs_vec};

use std::collections::HashMap;

use candle_core::Tensor;
use mnav_matcher::head::{HeadConfig, HeadTrace, MastHead};

fn head_list(inter: &HashMap<String, Tensor>, view: usize) -> Vec<Tensor> {
    let enc = inter["enc_norm"].narrow(0, view - 1, 1).unwrap();
    let dec = if view == 1 { "dec_blocks" } else { "dec_blocks2" };
    let mut list = vec![enc];
    for i in 0..3 {
        list.push(inter[&format!("{dec}.{i}")].clone());
    }
    list.push(inter[&format!("dec_norm.view{view}")].clone());
    list
}

fn check(name: &str, got: &Tensor, want: &Tensor, tol: f32) -> f32 {
    let e = max_abs(got, want);
    eprintln!("{name}: max-abs {e:.3e}");
    assert!(e <= tol, "{name}: max-abs {e} > {tol}");
    e
}

#[test]
fn heads_match_pair1_fwd12() {
    check_heads_pair1(false);
}

/// The candle-ops path (what non-CPU devices run) against the same numbers.
#[test]
fn heads_match_pair1_fwd12_on_candle_ops() {
    check_heads_pair1(true);
}

fn check_heads_pair1(candle_ops: bool) {
    let Some(dir) = fixtures() else { return };
    let inter = load(&dir.join("intermediates_pair1_fwd12.safetensors"));
    let outs = load(&dir.join("outputs_pair1.safetensors"));
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let cfg = HeadConfig::tiny_fixture();
    for view in [1usize, 2] {
        let mut head = MastHead::from_safetensors_bytes(&cfg, bytes.clone(), view).unwrap();
        if candle_ops {
            head = head.with_candle_ops();
        }
        let list = head_list(&inter, view);
        let tr: HeadTrace = head.forward_trace(&list, (3, 4), (48, 64)).unwrap();
        let pre = format!("downstream_head{view}");
        for i in 0..4 {
            check(
                &format!("{pre}.dpt.act_postprocess.{i}"),
                &tr.dpt.act_postprocess[i],
                &inter[&format!("{pre}.dpt.act_postprocess.{i}")],
                1e-4,
            );
            check(
                &format!("{pre}.dpt.scratch.layer_rn.{i}"),
                &tr.dpt.layer_rn[i],
                &inter[&format!("{pre}.dpt.scratch.layer_rn.{i}")],
                1e-4,
            );
        }
        let rn = [
            ("refinenet4", &tr.dpt.refinenet4),
            ("refinenet3", &tr.dpt.refinenet3),
            ("refinenet2", &tr.dpt.refinenet2),
            ("refinenet1", &tr.dpt.refinenet1),
        ];
        for (n, t) in rn {
            let k = format!("{pre}.dpt.scratch.{n}");
            check(&k, t, &inter[&k], 1e-4);
        }
        check(
            &format!("{pre}.dpt.head"),
            &tr.dpt.head,
            &inter[&format!("{pre}.dpt.head")],
            1e-4,
        );
        check(
            &format!("{pre}.head_local_features"),
            &tr.local_features,
            &inter[&format!("{pre}.head_local_features")],
            1e-4,
        );
        check(
            &format!("{pre}.pre_postprocess"),
            &tr.pre_postprocess,
            &inter[&format!("{pre}.pre_postprocess")],
            1e-4,
        );
        let o = &tr.output;
        assert_eq!((o.height, o.width, o.desc_dim), (48, 64, 24));
        let pk = if view == 1 { "pts3d" } else { "pts3d_in_other_view" };
        let finals = [
            (pk, &o.pts3d, 1e-4f32),
            ("conf", &o.conf, 5e-5),
            ("desc", &o.desc, 5e-5),
            ("desc_conf", &o.desc_conf, 5e-5),
        ];
        for (k, v, tol) in finals {
            let key = format!("fwd12.view{view}.{k}");
            let e = max_abs_vec(v, &outs[&key]);
            eprintln!("{key}: max-abs {e:.3e}");
            assert!(e <= tol, "{key}: max-abs {e} > {tol}");
        }
    }
}

#[test]
fn head_rejects_bad_grid() {
    let Some(dir) = fixtures() else { return };
    let inter = load(&dir.join("intermediates_pair1_fwd12.safetensors"));
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let head = MastHead::from_safetensors_bytes(&HeadConfig::tiny_fixture(), bytes, 1).unwrap();
    let list = head_list(&inter, 1);
    assert!(head.forward(&list, (3, 3), (48, 48)).is_err());
    assert!(head.forward(&list, (3, 4), (48, 60)).is_err());
    assert!(head.forward(&list[..2], (3, 4), (48, 64)).is_err());
}
