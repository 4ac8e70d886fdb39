#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Parity of fast reciprocal NN matching against `matches.safetensors` of the `mast3r-tiny` fixtures.

mod common;
use common::{fixture_dir as fixtures, load_safetensors as load};

use std::collections::HashMap;

use candle_core::{DType, Tensor};
use mnav_matcher::matching::{
    DescMap, MatchOptions, Matches, NnBackend, ViewFeatures, fast_reciprocal_nns, sparse_ga_correspondences,
};

/// `(h, w, values)` of a `[1, H, W, (C)]` tensor.
fn hw_vals(t: &Tensor) -> (usize, usize, Vec<f32>) {
    let d = t.dims();
    (d[1], d[2], t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
}

fn xy(t: &Tensor) -> Vec<[usize; 2]> {
    t.to_dtype(DType::I64)
        .unwrap()
        .to_vec2::<i64>()
        .unwrap()
        .into_iter()
        .map(|r| [r[0] as usize, r[1] as usize])
        .collect()
}

fn assert_same(m: &Matches, want: &HashMap<String, Tensor>, key: &str) {
    let w1 = xy(&want[&format!("{key}.xy_view1")]);
    let w2 = xy(&want[&format!("{key}.xy_view2")]);
    assert_eq!(m.len(), w1.len(), "{key}: count");
    assert_eq!(m.xy1, w1, "{key}: xy_view1");
    assert_eq!(m.xy2, w2, "{key}: xy_view2");
}

struct Maps {
    out: HashMap<String, Tensor>,
}

impl Maps {
    fn get(&self, k: &str) -> (usize, usize, Vec<f32>) {
        hw_vals(&self.out[k])
    }
}

#[test]
fn readme_dot_and_kdtree_match_exactly() {
    let Some(dir) = fixtures() else { return };
    let want = load(&dir.join("matches.safetensors"));
    for pair in 1..=3 {
        let maps = Maps {
            out: load(&dir.join(format!("outputs_pair{pair}.safetensors"))),
        };
        let (h1, w1, d1) = maps.get("fwd12.view1.desc");
        let (h2, w2, d2) = maps.get("fwd12.view2.desc");
        let m1 = DescMap::new(h1, w1, 24, &d1).unwrap();
        let m2 = DescMap::new(h2, w2, 24, &d2).unwrap();
        for s in [8usize, 4] {
            let opts = MatchOptions {
                subsample: s,
                ..Default::default()
            };
            let m = fast_reciprocal_nns(&m1, &m2, &opts).unwrap();
            eprintln!("pair{pair} s{s}: {} matches", m.len());
            assert_same(&m, &want, &format!("pair{pair}.readme_dot_s{s}"));
            if s == 8 {
                assert_same(&m, &want, &format!("pair{pair}.kdtree_l2_s8"));
                // The gemm backend and the single-threaded loop give the same result.
                for (threads, backend) in [(0, NnBackend::Gemm), (1, NnBackend::Loop)] {
                    let opts1 = MatchOptions {
                        threads,
                        backend,
                        ..opts.clone()
                    };
                    assert_eq!(fast_reciprocal_nns(&m1, &m2, &opts1).unwrap(), m);
                }
                // Border filter: a subset, every match 3 px inside both images.
                let ob = MatchOptions {
                    border: Some(3),
                    ..opts.clone()
                };
                let mb = fast_reciprocal_nns(&m1, &m2, &ob).unwrap();
                assert!(mb.len() <= m.len());
                for (a, b) in mb.xy1.iter().zip(&mb.xy2) {
                    assert!(a[0] >= 3 && a[0] < w1 - 3 && a[1] >= 3 && a[1] < h1 - 3);
                    assert!(b[0] >= 3 && b[0] < w2 - 3 && b[1] >= 3 && b[1] < h2 - 3);
                }
                let kept = m
                    .xy1
                    .iter()
                    .zip(&m.xy2)
                    .filter(|(a, b)| {
                        a[0] >= 3
                            && a[0] + 3 < w1
                            && a[1] >= 3
                            && a[1] + 3 < h1
                            && b[0] >= 3
                            && b[0] + 3 < w2
                            && b[1] >= 3
                            && b[1] + 3 < h2
                    })
                    .count();
                assert_eq!(kept, mb.len());
            }
        }
    }
}

#[test]
fn sparse_ga_matches_exactly() {
    let Some(dir) = fixtures() else { return };
    let want = load(&dir.join("matches.safetensors"));
    for pair in 1..=3 {
        let maps = Maps {
            out: load(&dir.join(format!("outputs_pair{pair}.safetensors"))),
        };
        // feat11 / feat21 from model(1, 2); feat22 / feat12 from model(2, 1).
        let keys = ["fwd12.view1", "fwd12.view2", "fwd21.view1", "fwd21.view2"];
        let loaded: Vec<_> = keys
            .iter()
            .map(|k| {
                let (h, w, d) = maps.get(&format!("{k}.desc"));
                let (_, _, c) = maps.get(&format!("{k}.desc_conf"));
                (h, w, d, c)
            })
            .collect();
        let feats: Vec<ViewFeatures<'_>> = loaded
            .iter()
            .map(|(h, w, d, c)| ViewFeatures {
                desc: DescMap::new(*h, *w, 24, d).unwrap(),
                desc_conf: c,
            })
            .collect();
        let opts = MatchOptions::default();
        let sm = sparse_ga_correspondences(&feats[0], &feats[1], &feats[2], &feats[3], &opts).unwrap();
        let key = format!("pair{pair}.sparse_ga_s8");
        eprintln!("{key}: {} matches", sm.matches.len());
        assert_same(&sm.matches, &want, &key);
        let wc = want[&format!("{key}.conf")].to_vec1::<f32>().unwrap();
        let err = sm
            .conf
            .iter()
            .zip(&wc)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        eprintln!("{key}: conf max-abs {err:.3e}");
        assert!(err <= 1e-6, "{key}: conf max-abs {err}");
        // Confidence filter keeps exactly the matches at or above the threshold.
        let thr = 1.0f32;
        let oc = MatchOptions {
            min_conf: Some(thr),
            ..Default::default()
        };
        let smc = sparse_ga_correspondences(&feats[0], &feats[1], &feats[2], &feats[3], &oc).unwrap();
        assert_eq!(smc.conf.len(), wc.iter().filter(|&&c| c >= thr).count());
        assert!(smc.conf.iter().all(|&c| c >= thr));
    }
}

#[test]
fn rejects_bad_shapes() {
    let v = vec![0f32; 10];
    assert!(DescMap::new(2, 2, 3, &v).is_err());
    let a = vec![1f32; 4 * 4 * 2];
    let b = vec![1f32; 4 * 4 * 3];
    let ma = DescMap::new(4, 4, 2, &a).unwrap();
    let mb = DescMap::new(4, 4, 3, &b).unwrap();
    assert!(fast_reciprocal_nns(&ma, &mb, &MatchOptions::default()).is_err());
}
