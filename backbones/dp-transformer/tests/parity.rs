//! Parity with a PyTorch TransformerForDiffusion (tools/make_dpt_fixture.py):
//! DP-named weights load by name and eval-mode outputs match within 1e-5.
use std::collections::HashMap;
use std::path::PathBuf;

use tch::{Device, Tensor};
use vadf_api::Denoiser;
use vadf_dp_transformer::{DpTransformer, TransformerConfig};

fn fixture(name: &str) -> (TransformerConfig, HashMap<String, Tensor>) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity");
    let cfg: TransformerConfig = serde_json::from_str(
        &std::fs::read_to_string(dir.join(format!("dpt_{name}.json"))).unwrap(),
    )
    .unwrap();
    let map = Tensor::read_safetensors(dir.join(format!("dpt_{name}.safetensors")))
        .unwrap()
        .into_iter()
        .collect();
    (cfg, map)
}

fn check(name: &str) {
    let (cfg, map) = fixture(name);
    let mut d = DpTransformer::new(cfg, Device::Cpu, 0).unwrap();
    let report = d.load_state_dict(&map).unwrap();
    assert_eq!(
        report.unused,
        vec![
            "io.cond",
            "io.expected",
            "io.sample",
            "io.timestep",
            "model._dummy_variable",
            "model.mask",
            "model.memory_mask"
        ]
    );
    // The masks DP registers as buffers equal the ones built here.
    assert!(map["model.mask"].equal(d.model().mask().unwrap()));
    assert!(map["model.memory_mask"].equal(d.model().memory_mask().unwrap()));
    let y = d
        .predict(
            &map["io.sample"],
            &map["io.timestep"],
            &map["io.cond"],
            false,
        )
        .unwrap();
    let err = (&y - &map["io.expected"]).abs().max().double_value(&[]);
    let scale = map["io.expected"].abs().max().double_value(&[]);
    eprintln!("{name}: max abs error {err:.3e}, output scale {scale:.3}");
    assert!(
        scale > 0.05,
        "fixture output too small to be a check: {scale}"
    );
    assert!(err < 1e-5, "{name}: max abs error {err}");
}

#[test]
fn matches_pytorch_mlp_cond_encoder() {
    check("tiny");
}

#[test]
fn matches_pytorch_transformer_cond_encoder() {
    check("tiny_enc");
}
