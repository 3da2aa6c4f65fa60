//! `vadf import`: a DP policy state_dict and a LeRobot checkpoint written by
//! PyTorch (tools/make_parity_fixtures.py import) become vadf checkpoints
//! whose network reproduces PyTorch's output (through `vadf inspect forward`)
//! and whose normalisers are DP's / LeRobot's; broken inputs are named errors.
use std::path::{Path, PathBuf};

use tch::Tensor;
use vadf_runtime::checkpoint::{read_normalizers, Weights};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/import")
}

fn expected() -> Vec<(String, Tensor)> {
    Tensor::read_safetensors(fixtures().join("expected.safetensors")).unwrap()
}

fn get(t: &[(String, Tensor)], name: &str) -> Tensor {
    t.iter().find(|(n, _)| n == name).unwrap().1.shallow_clone()
}

/// Runs `vadf inspect forward` on the fixture inputs; max |ours - PyTorch|.
fn forward_error(ckpt: &Path, tmp: &Path) -> f64 {
    let e = expected();
    let inputs = tmp.join("inputs.safetensors");
    Tensor::write_safetensors(
        &[
            ("sample", get(&e, "sample")),
            ("timestep", get(&e, "timestep")),
            ("obs", get(&e, "obs")),
        ],
        &inputs,
    )
    .unwrap();
    let out = tmp.join("out.safetensors");
    vadf::cli::inspect::forward(ckpt, &inputs, &out, Weights::Ema, &Default::default()).unwrap();
    let got = get(&Tensor::read_safetensors(&out).unwrap(), "output");
    (got - get(&e, "output")).abs().max().double_value(&[])
}

fn close(a: &[f32], b: &Tensor, what: &str) {
    let b = Vec::<f32>::try_from(b).unwrap();
    assert_eq!(a.len(), b.len(), "{what}");
    for (x, y) in a.iter().zip(&b) {
        assert!(
            (x - y).abs() <= 1e-6 * y.abs().max(1.0),
            "{what}: {a:?} vs {b:?}"
        );
    }
}

#[test]
fn dp_state_dict_imports_and_matches_pytorch() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("ck");
    let r = vadf::cli::import::import_dp(
        &fixtures().join("dp_policy.safetensors"),
        &fixtures().join("tiny.toml"),
        &ckpt,
        "obs",
    )
    .unwrap();
    assert_eq!((r.tensors, r.parameters), (100, 18146));
    // input_stats are DP's, not needed
    assert_eq!(r.unused.len(), 8, "{:?}", r.unused);
    let err = forward_error(&ckpt, tmp.path());
    assert!(err <= 1e-5, "max |vadf - PyTorch| = {err}");
    let n = read_normalizers(&ckpt).unwrap();
    let e = expected();
    close(&n.obs.scale, &get(&e, "dp_obs_scale"), "obs scale");
    close(&n.obs.offset, &get(&e, "dp_obs_offset"), "obs offset");
    close(&n.action.scale, &get(&e, "dp_action_scale"), "action scale");
    close(
        &n.action.offset,
        &get(&e, "dp_action_offset"),
        "action offset",
    );
    assert_eq!(n.dims.state_dim, 3);
}

#[test]
fn lerobot_checkpoint_imports_and_matches_pytorch() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("ck");
    let r = vadf::cli::import::import_lerobot(
        &fixtures().join("lerobot"),
        &fixtures().join("tiny.toml"),
        &ckpt,
        false,
    )
    .unwrap();
    assert_eq!(r.tensors, 100);
    assert_eq!(r.normalizer_source, "LeRobot Normalize buffers");
    let err = forward_error(&ckpt, tmp.path());
    assert!(err <= 1e-5, "max |vadf - PyTorch| = {err}");
    let n = read_normalizers(&ckpt).unwrap();
    let e = expected();
    close(&n.obs.scale, &get(&e, "lerobot_obs_scale"), "obs scale");
    close(&n.obs.offset, &get(&e, "lerobot_obs_offset"), "obs offset");
    close(
        &n.action.scale,
        &get(&e, "lerobot_action_scale"),
        "action scale",
    );
    close(
        &n.action.offset,
        &get(&e, "lerobot_action_offset"),
        "action offset",
    );
}

fn dp_tensors() -> Vec<(String, Tensor)> {
    Tensor::read_safetensors(fixtures().join("dp_policy.safetensors")).unwrap()
}

#[test]
fn missing_tensor_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let t: Vec<(String, Tensor)> = dp_tensors()
        .into_iter()
        .filter(|(n, _)| n != "model.mid_modules.0.cond_encoder.1.weight")
        .collect();
    let f = tmp.path().join("sd.safetensors");
    Tensor::write_safetensors(&t, &f).unwrap();
    let e = vadf::cli::import::import_dp(
        &f,
        &fixtures().join("tiny.toml"),
        &tmp.path().join("ck"),
        "obs",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("`model.mid_modules.0.cond_encoder.1.weight`") && e.contains("is missing"),
        "{e}"
    );
    assert!(!tmp.path().join("ck").exists());
    // a missing normaliser
    let t: Vec<(String, Tensor)> = dp_tensors()
        .into_iter()
        .filter(|(n, _)| n != "normalizer.params_dict.action.offset")
        .collect();
    Tensor::write_safetensors(&t, &f).unwrap();
    let e = vadf::cli::import::import_dp(
        &f,
        &fixtures().join("tiny.toml"),
        &tmp.path().join("ck"),
        "obs",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("normalizer.params_dict.action.offset"), "{e}");
}

#[test]
fn unexpected_tensor_is_named_in_the_source_spelling() {
    let tmp = tempfile::tempdir().unwrap();
    let mut t = dp_tensors();
    t.push((
        "model.down_modules.9.0.residual_conv.weight".into(),
        Tensor::zeros([2], (tch::Kind::Float, tch::Device::Cpu)),
    ));
    let f = tmp.path().join("sd.safetensors");
    Tensor::write_safetensors(&t, &f).unwrap();
    let e = vadf::cli::import::import_dp(
        &f,
        &fixtures().join("tiny.toml"),
        &tmp.path().join("ck"),
        "obs",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("`model.down_modules.9.0.residual_conv.weight` [2] is not a variable"),
        "{e}"
    );
    assert!(!tmp.path().join("ck").exists());
}

#[test]
fn shape_mismatch_names_the_tensor_and_both_shapes() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = std::fs::read_to_string(fixtures().join("tiny.toml"))
        .unwrap()
        .replace("kernel_size = 5", "kernel_size = 3");
    let c = tmp.path().join("k3.toml");
    std::fs::write(&c, cfg).unwrap();
    let e = vadf::cli::import::import_dp(
        &fixtures().join("dp_policy.safetensors"),
        &c,
        &tmp.path().join("ck"),
        "obs",
    )
    .unwrap_err()
    .to_string();
    // the first conv of the first block: [8, 2, 3] configured, [8, 2, 5] stored
    assert!(
        e.contains("model.down_modules.0.0.blocks.0.block.0.weight"),
        "{e}"
    );
    assert!(e.contains("[8, 2, 3]") && e.contains("[8, 2, 5]"), "{e}");
    // LeRobot names in LeRobot's own spelling
    let e = vadf::cli::import::import_lerobot(
        &fixtures().join("lerobot"),
        &c,
        &tmp.path().join("ck"),
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("kernel_size: config 3, config.json 5"), "{e}");
}

#[test]
fn lerobot_settings_and_normalisers_are_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = std::fs::read_to_string(fixtures().join("tiny.toml"))
        .unwrap()
        .replace("n_groups = 4", "n_groups = 8");
    let c = tmp.path().join("g8.toml");
    std::fs::write(&c, cfg).unwrap();
    let e = vadf::cli::import::import_lerobot(
        &fixtures().join("lerobot"),
        &c,
        &tmp.path().join("ck"),
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("n_groups: config 8, config.json 4"), "{e}");
    // without normaliser buffers: an error, or identity on request
    let dir = tmp.path().join("lr");
    std::fs::create_dir(&dir).unwrap();
    std::fs::copy(
        fixtures().join("lerobot/config.json"),
        dir.join("config.json"),
    )
    .unwrap();
    let t: Vec<(String, Tensor)> =
        Tensor::read_safetensors(fixtures().join("lerobot/model.safetensors"))
            .unwrap()
            .into_iter()
            .filter(|(n, _)| n.starts_with("diffusion."))
            .collect();
    Tensor::write_safetensors(&t, dir.join("model.safetensors")).unwrap();
    let tiny = fixtures().join("tiny.toml");
    let e = vadf::cli::import::import_lerobot(&dir, &tiny, &tmp.path().join("ck"), false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("normalize_inputs.buffer_observation_state"),
        "{e}"
    );
    let r = vadf::cli::import::import_lerobot(&dir, &tiny, &tmp.path().join("ck"), true).unwrap();
    assert!(
        r.normalizer_source.starts_with("identity"),
        "{}",
        r.normalizer_source
    );
    let n = read_normalizers(&tmp.path().join("ck")).unwrap();
    assert_eq!(n.obs.scale, vec![1.0; 3]);
}

/// A DP-T policy `state_dict` as Diffusion Policy writes it: the
/// `TransformerForDiffusion` under `model.` with its `mask`, `memory_mask`
/// and `_dummy_variable` buffers (tools/make_dpt_fixture.py, from DP's module
/// structure), plus its `LinearNormalizer` parameters.
#[test]
fn dp_t_state_dict_as_dp_writes_it_imports_and_matches_pytorch() {
    let parity = fixtures().join("../parity");
    let all = Tensor::read_safetensors(parity.join("dpt_tiny.safetensors")).unwrap();
    let (io, mut sd): (Vec<_>, Vec<_>) = all.into_iter().partition(|(n, _)| n.starts_with("io."));
    assert!(sd.iter().any(|(n, _)| n == "model.memory_mask"));
    // identity normalisers, so the condition tokens reach the network as they are
    for (key, dim) in [("obs", 3), ("action", 2)] {
        let p = format!("normalizer.params_dict.{key}");
        sd.push((
            format!("{p}.scale"),
            Tensor::ones([dim], tch::kind::FLOAT_CPU),
        ));
        sd.push((
            format!("{p}.offset"),
            Tensor::zeros([dim], tch::kind::FLOAT_CPU),
        ));
    }
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("dpt_policy.safetensors");
    Tensor::write_safetensors(&sd, &src).unwrap();
    let ckpt = tmp.path().join("ck");
    let r = vadf::cli::import::import_dp(&src, &fixtures().join("dpt-tiny.toml"), &ckpt, "obs")
        .unwrap();
    // DP's mask buffers are not weights: left over, named
    for b in ["model._dummy_variable", "model.mask", "model.memory_mask"] {
        assert!(r.unused.iter().any(|u| u == b), "{b} not in {:?}", r.unused);
    }
    let err = dpt_forward_error(&ckpt, io);
    assert!(err <= 1e-5, "max |vadf - PyTorch| = {err}");
}

/// max |ours − PyTorch| of an imported DP-T on the fixture's `io.*` tensors.
fn dpt_forward_error(ckpt: &Path, io: Vec<(String, Tensor)>) -> f64 {
    let policy =
        vadf_runtime::policy::Policy::load(ckpt, Weights::Ema, 0, &Default::default()).unwrap();
    let map: std::collections::HashMap<_, _> = io.into_iter().collect();
    let y = tch::no_grad(|| {
        policy
            .denoiser
            .predict(
                &map["io.sample"],
                &map["io.timestep"],
                &map["io.cond"],
                false,
            )
            .unwrap()
    });
    (y - &map["io.expected"]).abs().max().double_value(&[])
}

/// The DP-T workspace checkpoint of tools/make_dp_ckpt_fixture.py: its
/// hydra config becomes dpt-tiny.toml's tables, the network PyTorch's.
#[test]
fn dp_t_workspace_ckpt_imports_in_one_step_with_its_hydra_config() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("dpt");
    vadf::cli::import::import_dp_ckpt(&fixtures().join("dpt_workspace.ckpt"), None, &out, "obs")
        .unwrap();
    let cfg: toml::Table =
        toml::from_str(&std::fs::read_to_string(tmp.path().join("dpt.toml")).unwrap()).unwrap();
    let want: toml::Table =
        toml::from_str(&std::fs::read_to_string(fixtures().join("dpt-tiny.toml")).unwrap())
            .unwrap();
    assert_eq!(cfg["policy"], want["policy"]);
    for (k, v) in want["backbone"].as_table().unwrap() {
        assert_eq!(&cfg["backbone"][k], v, "backbone.{k}");
    }
    let io: Vec<_> = Tensor::read_safetensors(fixtures().join("../parity/dpt_tiny.safetensors"))
        .unwrap()
        .into_iter()
        .filter(|(n, _)| n.starts_with("io."))
        .collect();
    let err = dpt_forward_error(&out, io);
    assert!(err <= 1e-5, "max |vadf - PyTorch| = {err}");
}

/// A Diffusion Policy workspace checkpoint as DP writes it (dill, OmegaConf
/// cfg; tools/make_dp_ckpt_fixture.py): one step to a vadf checkpoint and
/// config, the same weights as the exported state_dict's, PyTorch's output.
#[test]
fn dp_workspace_ckpt_imports_in_one_step_with_its_hydra_config() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pusht-like");
    vadf::cli::import::import_dp_ckpt(&fixtures().join("dp_workspace.ckpt"), None, &out, "obs")
        .unwrap();
    let cfg: toml::Table =
        toml::from_str(&std::fs::read_to_string(tmp.path().join("pusht-like.toml")).unwrap())
            .unwrap();
    let want: toml::Table =
        toml::from_str(&std::fs::read_to_string(fixtures().join("tiny.toml")).unwrap()).unwrap();
    for table in ["policy", "backbone"] {
        assert_eq!(cfg[table], want[table], "[{table}] from the hydra config");
    }
    assert_eq!(cfg["noise"]["kind"].as_str(), Some("ddpm"));
    assert_eq!(cfg["noise"]["num_train_timesteps"].as_integer(), Some(100));
    let err = forward_error(&out, tmp.path());
    assert!(err <= 1e-5, "max |vadf - PyTorch| = {err}");
    let by_sd = tmp.path().join("by-state-dict");
    vadf::cli::import::import_dp(
        &fixtures().join("dp_policy.safetensors"),
        &fixtures().join("tiny.toml"),
        &by_sd,
        "obs",
    )
    .unwrap();
    for f in ["model.safetensors", "ema.safetensors", "normalizer.json"] {
        assert_eq!(
            std::fs::read(out.join(f)).unwrap(),
            std::fs::read(by_sd.join(f)).unwrap(),
            "{f}"
        );
    }
}

/// Opening a hostile pickle runs none of its code: its `os.system` call
/// becomes an inert placeholder, and the import fails saying what the file is not.
#[test]
fn a_hostile_ckpt_runs_no_code_and_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let marker = tmp.path().join("pwned");
    let ckpt = tmp.path().join("evil.ckpt");
    let py = format!(
        "import os, pickle\nclass E:\n    def __reduce__(self):\n        return (os.system, ('touch {}',))\n\
         pickle.dump({{'state_dicts': E()}}, open('{}', 'wb'))\n",
        marker.display(),
        ckpt.display()
    );
    let venv = std::env::var("VIRTUAL_ENV").expect("VIRTUAL_ENV: run through scripts/test.sh");
    let made = std::process::Command::new(format!("{venv}/bin/python3"))
        .args(["-c", &py])
        .status()
        .unwrap();
    assert!(made.success() && ckpt.is_file() && !marker.exists());
    let e = vadf::cli::import::import_dp_ckpt(&ckpt, None, &tmp.path().join("out"), "obs")
        .unwrap_err()
        .to_string();
    assert!(!marker.exists(), "the pickle's code ran");
    assert!(e.contains("evil.ckpt"), "{e}");
    assert!(!tmp.path().join("out").exists(), "nothing written");
}
