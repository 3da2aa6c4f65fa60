//! TorchScript denoiser against the PyTorch fixture (tools/make_torchscript_fixture.py).
use std::collections::HashMap;
use std::path::PathBuf;

use tch::{nn::OptimizerConfig, Device, Kind, Tensor};
use vadf_api::testing::fixtures;
use vadf_api::{BuildContext, Denoiser, ObsBatch, PluginKind, PolicyDims, Registry};
use vadf_torchscript::TorchScriptDenoiser;

/// One intra-op thread: on a small shared machine OpenMP's spin-waiting
/// otherwise dominates these tiny networks (15x slower measured on 2 busy cores).
fn one_thread() {
    tch::set_num_threads(1);
}

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/torchscript")
}

fn io() -> HashMap<String, Tensor> {
    Tensor::read_safetensors(dir().join("io.safetensors"))
        .unwrap()
        .into_iter()
        .collect()
}

/// The fixture's dims: horizon 4, action 2, 2 obs steps of 3.
fn dims() -> PolicyDims {
    fixtures::dims(3, 2, 4)
}

fn ctx<'a>(reg: &'a Registry, file: PathBuf) -> BuildContext<'a> {
    fixtures::context(reg, dims())
        .with_file(file)
        .with_key("backbone")
}

fn obs(state: &Tensor) -> ObsBatch {
    ObsBatch {
        state: state.shallow_clone(),
        image: None,
        points: None,
    }
}

fn max_err(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn plugin_matches_pytorch_outputs() {
    one_thread();
    let reg = Registry::with_builtins().unwrap();
    // `path` is relative to the config file's folder.
    let c = ctx(&reg, dir().join("config.toml"));
    let table: vadf_api::toml::Table = "kind = \"torchscript\"\npath = \"eps_mlp.pt\""
        .parse()
        .unwrap();
    reg.validate(&c, PluginKind::Denoiser, &table).unwrap();
    let d = reg.build_denoiser(&c, &table).unwrap();
    let io = io();
    let cond = d.encode(&obs(&io["obs"]), false).unwrap();
    // encode flattens the window step-major
    assert_eq!(cond.size(), vec![3, 6]);
    assert!(cond.equal(&io["cond"]));
    let y = d
        .predict(&io["sample"], &io["timestep"], &cond, false)
        .unwrap();
    let e = max_err(&y, &io["expected"]);
    assert!(e < 1e-5, "max abs error {e}");
    assert!(io["expected"].abs().max().double_value(&[]) > 0.01);
    assert!(!d.var_store().trainable_variables().is_empty());
}

#[test]
fn obs_encoder_path_matches_pytorch() {
    one_thread();
    let d = TorchScriptDenoiser::load(
        dir().join("eps_mlp_enc.pt"),
        Some(&dir().join("obs_encoder.pt")),
        &dims(),
        Device::Cpu,
    )
    .unwrap();
    assert_eq!(d.cond_dim(), 5);
    let io = io();
    let cond = d.encode(&obs(&io["obs"]), false).unwrap();
    assert!(max_err(&cond, &io["cond_enc"]) < 1e-6);
    let y = d
        .predict(&io["sample"], &io["timestep"], &cond, false)
        .unwrap();
    assert!(max_err(&y, &io["expected_enc"]) < 1e-5);
    let names: Vec<String> = d.var_store().variables().into_keys().collect();
    assert!(
        names.iter().any(|n| n.starts_with("obs_encoder.")),
        "{names:?}"
    );
    assert!(names.iter().any(|n| n.starts_with("net.")), "{names:?}");
}

#[test]
fn fine_tuning_through_the_var_store_reduces_the_loss() {
    one_thread();
    tch::manual_seed(0);
    let d = TorchScriptDenoiser::load(
        dir().join("eps_mlp_enc.pt"),
        Some(&dir().join("obs_encoder.pt")),
        &dims(),
        Device::Cpu,
    )
    .unwrap();
    let mut opt = tch::nn::Adam::default().build(d.var_store(), 1e-2).unwrap();
    let io = io();
    let target = Tensor::randn([3, 4, 2], (Kind::Float, Device::Cpu));
    let enc_before = d.var_store().variables()["obs_encoder.lin_weight"].copy();
    let mut losses = Vec::new();
    for _ in 0..30 {
        let cond = d.encode(&obs(&io["obs"]), true).unwrap();
        let y = d
            .predict(&io["sample"], &io["timestep"], &cond, true)
            .unwrap();
        let loss = (y - &target).square().mean(Kind::Float);
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    assert!(losses[29] < 0.5 * losses[0], "{losses:?}");
    // the encoder is trained too
    assert!(!enc_before.equal(&d.var_store().variables()["obs_encoder.lin_weight"]));
}

#[test]
fn var_store_shares_storage_with_the_module() {
    one_thread();
    let d =
        TorchScriptDenoiser::load(dir().join("eps_mlp.pt"), None, &dims(), Device::Cpu).unwrap();
    let io = io();
    let cond = d.encode(&obs(&io["obs"]), false).unwrap();
    tch::no_grad(|| {
        for (_, mut v) in d.var_store().variables() {
            let _ = v.fill_(0.0);
        }
    });
    let y = d
        .predict(&io["sample"], &io["timestep"], &cond, false)
        .unwrap();
    // all weights and biases zero -> output zero
    assert_eq!(y.abs().max().double_value(&[]), 0.0);
}

#[test]
fn errors_are_clear() {
    one_thread();
    let tmp = tempfile::tempdir().unwrap();
    let e = TorchScriptDenoiser::load(tmp.path().join("missing.pt"), None, &dims(), Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.pt") && e.contains("not found"), "{e}");
    let junk = tmp.path().join("junk.pt");
    std::fs::write(&junk, b"definitely not a zip archive").unwrap();
    let e = TorchScriptDenoiser::load(&junk, None, &dims(), Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("junk.pt") && e.contains("not a TorchScript module"),
        "{e}"
    );
    let e = TorchScriptDenoiser::load(dir().join("bad_shape.pt"), None, &dims(), Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("network output") && e.contains("[1, 4, 2]") && e.contains("[1, 8]"),
        "{e}"
    );
    // a network that does not take the documented inputs: the obs encoder as network
    let e = TorchScriptDenoiser::load(dir().join("obs_encoder.pt"), None, &dims(), Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("network failed") && e.contains("timestep [B] int64"),
        "{e}"
    );

    let d =
        TorchScriptDenoiser::load(dir().join("eps_mlp.pt"), None, &dims(), Device::Cpu).unwrap();
    let io = io();
    let bad = Tensor::zeros([3, 7], (Kind::Float, Device::Cpu));
    let e = d
        .predict(&io["sample"], &io["timestep"], &bad, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cond") && e.contains("[3, 6]") && e.contains("[3, 7]"),
        "{e}"
    );
    let e = d
        .encode(
            &obs(&Tensor::zeros([3, 2, 4], (Kind::Float, Device::Cpu))),
            false,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("obs.state"), "{e}");

    let reg = Registry::with_builtins().unwrap();
    let c = ctx(&reg, dir().join("config.toml"));
    for (toml, key) in [
        (
            "kind = \"torchscript\"\npath = \"nope.pt\"",
            "backbone.path",
        ),
        (
            "kind = \"torchscript\"\npath = \"eps_mlp.pt\"\nobs_encoder = \"nope.pt\"",
            "backbone.obs_encoder",
        ),
        ("kind = \"torchscript\"", "path"),
        (
            "kind = \"torchscript\"\npath = \"eps_mlp.pt\"\nfile = 1",
            "file",
        ),
    ] {
        let table: vadf_api::toml::Table = toml.parse().unwrap();
        let e = reg
            .validate(&c, PluginKind::Denoiser, &table)
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{toml}: {e}");
    }
}
