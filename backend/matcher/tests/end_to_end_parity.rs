//! The whole network on the fixture's model-size inputs: backbone and both heads against the official
//! outputs of every pair, in both directions (README §6 tolerances: pts3d 1e-4, the rest 5e-5).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::max_abs_vec as max_abs;

use std::path::PathBuf;

use candle_core::Device;
use mnav_matcher::head::{HeadConfig, MastHead};
use mnav_matcher::{Mast3rBackbone, Mast3rConfig, Mast3rWeights};

#[test]
fn backbone_and_heads_reproduce_the_official_outputs() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/mast3r-tiny");
    if !dir.exists() {
        eprintln!("skipped: {} is not there", dir.display());
        return;
    }
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let weights = Mast3rWeights::from_safetensors_bytes(&bytes, &Device::Cpu).unwrap();
    let backbone = Mast3rBackbone::load(&Mast3rConfig::tiny_fixture(), &weights).unwrap();
    let head_config = HeadConfig::tiny_fixture();
    let head1 = MastHead::from_safetensors_bytes(&head_config, bytes.clone(), 1).unwrap();
    let head2 = MastHead::from_safetensors_bytes(&head_config, bytes, 2).unwrap();
    let inputs = candle_core::safetensors::load_buffer(
        &std::fs::read(dir.join("inputs.safetensors")).unwrap(),
        &Device::Cpu,
    )
    .unwrap();
    for pair in 1..=3 {
        let file = dir.join(format!("outputs_pair{pair}.safetensors"));
        let expected =
            candle_core::safetensors::load_buffer(&std::fs::read(file).unwrap(), &Device::Cpu).unwrap();
        let a = &inputs[&format!("pair{pair}.view1.img")];
        let b = &inputs[&format!("pair{pair}.view2.img")];
        for (direction, first, second) in [("fwd12", a, b), ("fwd21", b, a)] {
            let (v1, v2) = backbone.forward(first, second).unwrap();
            let o1 = head1
                .forward(&v1.hidden, v1.grid, (first.dims()[2], first.dims()[3]))
                .unwrap();
            let o2 = head2
                .forward(&v2.hidden, v2.grid, (second.dims()[2], second.dims()[3]))
                .unwrap();
            let key = |view: &str, name: &str| &expected[&format!("{direction}.{view}.{name}")];
            let checks = [
                ("view1.pts3d", max_abs(&o1.pts3d, key("view1", "pts3d")), 1e-4),
                ("view1.conf", max_abs(&o1.conf, key("view1", "conf")), 5e-5),
                ("view1.desc", max_abs(&o1.desc, key("view1", "desc")), 5e-5),
                (
                    "view1.desc_conf",
                    max_abs(&o1.desc_conf, key("view1", "desc_conf")),
                    5e-5,
                ),
                (
                    "view2.pts3d_in_other_view",
                    max_abs(&o2.pts3d, key("view2", "pts3d_in_other_view")),
                    1e-4,
                ),
                ("view2.conf", max_abs(&o2.conf, key("view2", "conf")), 5e-5),
                ("view2.desc", max_abs(&o2.desc, key("view2", "desc")), 5e-5),
                (
                    "view2.desc_conf",
                    max_abs(&o2.desc_conf, key("view2", "desc_conf")),
                    5e-5,
                ),
            ];
            for (name, error, tolerance) in checks {
                assert!(
                    error <= tolerance,
                    "pair {pair} {direction} {name}: max-abs {error:e} > {tolerance:e}"
                );
            }
        }
    }
}
