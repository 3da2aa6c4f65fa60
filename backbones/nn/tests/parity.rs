//! Parity with Diffusion Policy's PyTorch ConditionalUnet1D: tiny networks
//! recorded by `tools/make_parity_fixtures.py` (weights under DP's
//! `state_dict` names, inputs, outputs) must give the same output here after
//! `load_strict`, within 1e-5 absolute + 1e-5 relative.
use std::path::PathBuf;

use tch::nn::VarStore;
use tch::{Device, Tensor};
use vadf_nn::{count_parameters, load_strict, strip_prefix, ConditionalUnet1D, UnetConfig};

fn fixture(name: &str) -> (UnetConfig, serde_json::Value, Vec<(String, Tensor)>) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap())
            .unwrap();
    let cfg = UnetConfig {
        input_dim: meta["input_dim"].as_i64().unwrap(),
        global_cond_dim: meta["global_cond_dim"].as_i64(),
        diffusion_step_embed_dim: meta["diffusion_step_embed_dim"].as_i64().unwrap(),
        down_dims: meta["down_dims"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect(),
        kernel_size: meta["kernel_size"].as_i64().unwrap(),
        n_groups: meta["n_groups"].as_i64().unwrap(),
        cond_predict_scale: meta["cond_predict_scale"].as_bool().unwrap(),
    };
    let t = Tensor::read_safetensors(dir.join(format!("{name}.safetensors"))).unwrap();
    (cfg, meta, t)
}

fn check(name: &str) {
    let (cfg, meta, tensors) = fixture(name);
    let vs = VarStore::new(Device::Cpu);
    let net = ConditionalUnet1D::new(&vs.root(), &cfg).unwrap();
    assert_eq!(
        count_parameters(&vs) as u64,
        meta["n_parameters"].as_u64().unwrap(),
        "{name}: parameter count differs from PyTorch's"
    );
    let get = |n: &str| {
        tensors
            .iter()
            .find(|(k, _)| k == n)
            .unwrap_or_else(|| panic!("fixture lacks {n}"))
            .1
            .shallow_clone()
    };
    let weights = strip_prefix(&tensors, "weights");
    let report = load_strict(&vs, &weights, |_| false).unwrap();
    assert_eq!(report.loaded, weights.len());
    assert!(report.unused.is_empty(), "{:?}", report.unused);
    let out = net
        .forward(
            &get("input.sample"),
            &get("input.timesteps"),
            Some(&get("input.global_cond")),
        )
        .unwrap();
    let want = get("expected.output");
    assert_eq!(out.size(), want.size());
    let diff = (&out - &want).abs();
    let excess = (&diff / (want.abs() * 1e-5 + 1e-5)).max().double_value(&[]);
    eprintln!(
        "{name}: max |diff| = {:e}, {excess} tolerances, bit-exact: {}",
        diff.max().double_value(&[]),
        out.equal(&want)
    );
    assert!(excess <= 1.0, "{name}: output off by {excess} tolerances");
}

#[test]
fn film_scale_unet_matches_pytorch() {
    check("unet_scale");
}

#[test]
fn film_bias_three_level_unet_matches_pytorch() {
    check("unet_bias");
}
