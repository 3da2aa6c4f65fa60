//! A whole DP3 policy (encoder + U-Net) against PyTorch (tools/make_dp3_fixture.py).
use std::collections::HashMap;
use std::path::PathBuf;

use tch::{Device, Tensor};
use vadf_api::{Denoiser, ObsBatch, PolicyDims};
use vadf_dp3::{load_named, Dp3, Dp3Encoder, Dp3Params, EncoderConfig};

/// One intra-op thread: on a small shared machine OpenMP's spin-waiting
/// otherwise dominates these tiny networks (15x slower measured on 2 busy cores).
fn one_thread() {
    tch::set_num_threads(1);
}

fn fixture() -> (serde_json::Value, HashMap<String, Tensor>) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("dp3_policy.json")).unwrap())
            .unwrap();
    let map = Tensor::read_safetensors(dir.join("dp3_policy.safetensors"))
        .unwrap()
        .into_iter()
        .collect();
    (meta, map)
}

fn max_err(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn policy_matches_pytorch() {
    one_thread();
    let (m, map) = fixture();
    let u = |k: &str| m[k].as_u64().unwrap() as usize;
    let dims = PolicyDims {
        state_dim: u("state_dim"),
        action_dim: u("action_dim"),
        horizon: u("horizon"),
        n_obs_steps: u("n_obs_steps"),
        n_action_steps: 1,
        image_size: None,
        n_points: Some(u("n_points")),
        state_indices: None,
    };
    let params = Dp3Params {
        diffusion_step_embed_dim: m["diffusion_step_embed_dim"].as_i64().unwrap(),
        down_dims: m["down_dims"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect(),
        kernel_size: m["kernel_size"].as_i64().unwrap(),
        n_groups: m["n_groups"].as_i64().unwrap(),
        ..Dp3Params::default()
    };
    let d = Dp3::new(params.to_config(&dims).unwrap(), Device::Cpu, 0).unwrap();
    // same parameter count as the PyTorch policy
    assert_eq!(d.num_parameters(), m["n_parameters"].as_i64().unwrap());
    let report = d.load_state_dict(&map).unwrap();
    assert!(
        report.unused.iter().all(|k| k.starts_with("io.")),
        "{:?}",
        report.unused
    );
    let obs = ObsBatch {
        state: map["io.state"].shallow_clone(),
        image: None,
        points: Some(map["io.points"].shallow_clone()),
    };
    let cond = d.encode(&obs, false).unwrap();
    let e_cond = max_err(&cond, &map["io.cond"]);
    let y = d
        .predict(&map["io.sample"], &map["io.timestep"], &cond, false)
        .unwrap();
    let e_out = max_err(&y, &map["io.expected"]);
    eprintln!("dp3 policy: cond max abs error {e_cond:.3e}, output {e_out:.3e}");
    assert!(e_cond < 1e-5 && e_out < 1e-5, "{e_cond} {e_out}");
    assert!(map["io.expected"].abs().max().double_value(&[]) > 0.05);
}

#[test]
fn loader_names_mis_shaped_tensors() {
    one_thread();
    let (_, map) = fixture();
    // a state width of 6 instead of the fixture's 5
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let _ = Dp3Encoder::new(vs.root() / "obs_encoder", &EncoderConfig::dp3(6));
    let e = load_named(&vs, &map).unwrap_err().to_string();
    assert!(
        e.contains("`obs_encoder.state_mlp.0.weight`: model [64, 6], weights [64, 5]"),
        "{e}"
    );
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let _ = (vs.root() / "model").var("extra", &[2], tch::nn::Init::Const(0.0));
    let e = load_named(&vs, &map).unwrap_err().to_string();
    assert!(
        e.contains("1 missing") && e.contains("`model.extra` [2] is missing"),
        "{e}"
    );
}
