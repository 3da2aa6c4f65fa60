//! The `dp3` denoiser: shapes, FPS in encode, config errors, a training step,
//! parameter count.

use tch::{nn::OptimizerConfig, Device, Kind, Tensor};
use vadf_api::testing::fixtures;
use vadf_api::{BuildContext, Denoiser, ObsBatch, PluginKind, PolicyDims, Registry};
use vadf_dp3::{Dp3, Dp3Params};

/// One intra-op thread: on a small shared machine OpenMP's spin-waiting
/// otherwise dominates these tiny networks (15x slower measured on 2 busy cores).
fn one_thread() {
    tch::set_num_threads(1);
}

/// MetaWorld-like DP3 dims: agent_pos 9, action 4, horizon 4, 2 obs steps, 512 points.
fn dims() -> PolicyDims {
    PolicyDims {
        n_points: Some(512),
        state_indices: None,
        ..fixtures::dims(9, 4, 4)
    }
}

fn small() -> Dp3Params {
    Dp3Params {
        n_points: Some(32),
        down_dims: vec![16, 32],
        diffusion_step_embed_dim: 8,
        ..Dp3Params::default()
    }
}

fn ctx(reg: &Registry) -> BuildContext<'_> {
    fixtures::context(reg, dims())
        .with_file("/tmp/vadf-dp3-test/config.toml")
        .with_key("backbone")
        .with_seed(11)
}

fn batch(b: i64, n: i64) -> ObsBatch {
    ObsBatch {
        state: Tensor::randn([b, 2, 9], (Kind::Float, Device::Cpu)),
        image: None,
        points: Some(Tensor::rand([b, 2, n, 3], (Kind::Float, Device::Cpu))),
    }
}

#[test]
fn parameter_count_is_encoder_plus_unet() {
    one_thread();
    let d = Dp3::new(small().to_config(&dims()).unwrap(), Device::Cpu, 0).unwrap();
    let vars = d.var_store().variables();
    let count = |prefix: &str| -> i64 {
        vars.iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, t)| t.numel() as i64)
            .sum()
    };
    // PointNet 59,072 + state MLP (9*64+64) + (64*64+64)
    assert_eq!(count("obs_encoder."), 59_072 + 640 + 4_160);
    let unet: i64 = {
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let _ = vadf_dp3::ConditionalUnet1D::new(&vs.root(), &d.config().unet).unwrap();
        let n: i64 = vs.variables().values().map(|t| t.numel() as i64).sum();
        n
    };
    assert_eq!(count("model."), unet);
    assert_eq!(d.config().unet.global_cond_dim, Some(2 * 128));
    assert_eq!(d.num_parameters(), count("obs_encoder.") + unet);
}

#[test]
fn encode_samples_clouds_and_predict_has_sample_shape() {
    one_thread();
    tch::manual_seed(0);
    let d = Dp3::new(small().to_config(&dims()).unwrap(), Device::Cpu, 1).unwrap();
    // 100 raw points per cloud -> FPS to 32 inside encode
    let obs = batch(3, 100);
    let cond = d.encode(&obs, false).unwrap();
    assert_eq!(cond.size(), vec![3, 2 * 128]);
    // already-sampled clouds give the same features as letting encode sample them
    let pre = vadf_dp3::prepare_batch(obs.points.as_ref().unwrap(), None, 32).unwrap();
    let obs2 = ObsBatch {
        state: obs.state.shallow_clone(),
        image: None,
        points: Some(pre),
    };
    assert!(d
        .encode(&obs2, false)
        .unwrap()
        .allclose(&cond, 1e-6, 1e-6, false));
    let x = Tensor::randn([3, 4, 4], (Kind::Float, Device::Cpu));
    let y = d
        .predict(&x, &Tensor::from_slice(&[0i64, 5, 9]), &cond, false)
        .unwrap();
    assert_eq!(y.size(), vec![3, 4, 4]);
}

#[test]
fn training_steps_reduce_the_loss() {
    one_thread();
    tch::manual_seed(0);
    let d = Dp3::new(small().to_config(&dims()).unwrap(), Device::Cpu, 2).unwrap();
    let mut opt = tch::nn::Adam::default().build(d.var_store(), 1e-3).unwrap();
    let obs = batch(4, 32);
    let x = Tensor::randn([4, 4, 4], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[1i64, 20, 50, 90]);
    let target = Tensor::randn([4, 4, 4], (Kind::Float, Device::Cpu));
    let before = d.var_store().variables()["obs_encoder.extractor.mlp.0.weight"].copy();
    let mut losses = Vec::new();
    for _ in 0..25 {
        let cond = d.encode(&obs, true).unwrap();
        let y = d.predict(&x, &t, &cond, true).unwrap();
        let loss = (y - &target).square().mean(Kind::Float);
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    assert!(losses[24] < 0.7 * losses[0], "{losses:?}");
    assert!(!before.equal(&d.var_store().variables()["obs_encoder.extractor.mlp.0.weight"]));
}

#[test]
fn plugin_builds_and_errors_are_named() {
    one_thread();
    let reg = Registry::with_builtins().unwrap();
    let c = ctx(&reg);
    let ok: vadf_api::toml::Table = r#"
        kind = "dp3"
        n_points = 64
        down_dims = [16, 32]
        diffusion_step_embed_dim = 8
        crop = { min = [0.0, 0.0, 0.0], max = [1.0, 1.0, 1.0] }
    "#
    .parse()
    .unwrap();
    reg.validate(&c, PluginKind::Denoiser, &ok).unwrap();
    let d = reg.build_denoiser(&c, &ok).unwrap();
    let names: Vec<String> = d.var_store().variables().into_keys().collect();
    assert!(
        names
            .iter()
            .any(|n| n == "model.diffusion_step_encoder.1.weight"),
        "{names:?}"
    );
    assert!(names.iter().any(|n| n == "obs_encoder.state_mlp.2.bias"));
    let e = d
        .encode(
            &ObsBatch {
                points: None,
                ..batch(1, 64)
            },
            false,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("obs.points"), "{e}");

    for (extra, key, word) in [
        ("final_norm = \"batchnorm\"", "final_norm", "layernorm"),
        (
            "condition_type = \"cross_attention_add\"",
            "condition_type",
            "film",
        ),
        (
            "down_dims = [16, 32, 64, 128]",
            "down_dims",
            "multiple of 8",
        ),
        (
            "crop = { min = [1.0, 0.0, 0.0], max = [0.0, 1.0, 1.0] }",
            "crop",
            "min <= max",
        ),
        ("state_mlp_size = []", "state_mlp_size", "one or more"),
        ("n_point = 3", "n_point", "unknown field"),
    ] {
        let t: vadf_api::toml::Table = format!("kind = \"dp3\"\n{extra}").parse().unwrap();
        let e = reg
            .validate(&c, PluginKind::Denoiser, &t)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("backbone") && e.contains(key) && e.contains(word),
            "{extra}: {e}"
        );
    }
}
