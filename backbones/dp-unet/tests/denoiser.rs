//! The `dp-unet` Denoiser: reference parameter count, DP parity through the
//! trait, shape errors naming the tensor, seeding, and that it trains.
use std::path::PathBuf;

use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};
use vadf_api::testing::fixtures::{self, dims};
use vadf_api::{
    BuildContext, Denoiser, NoiseScheduler, ObsBatch, PluginKind, PolicyDims, Registry, VadfError,
};
use vadf_dp_unet::{DpUnet, DpUnetConfig};

/// Tests draw from torch's global RNG (seeding, randn): run them one at a time
/// so a seeded construction is not interleaved with another test's draws.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rng_lock() -> std::sync::MutexGuard<'static, ()> {
    // tiny networks: intra-op threads only contend on a shared 2-core machine
    tch::set_num_threads(1);
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

fn ctx(reg: &Registry, policy: PolicyDims) -> BuildContext<'_> {
    fixtures::context(reg, policy)
        .with_file("run.toml")
        .with_key("policy.backbone")
        .with_seed(7)
}

fn tiny() -> DpUnetConfig {
    DpUnetConfig {
        diffusion_step_embed_dim: 16,
        down_dims: vec![16, 32],
        kernel_size: 5,
        n_groups: 8,
        cond_predict_scale: true,
        obs_as_global_cond: true,
        image_encoder: None,
    }
}

fn obs(b: i64, to: i64, ds: i64) -> ObsBatch {
    ObsBatch {
        state: Tensor::randn([b, to, ds], (Kind::Float, Device::Cpu)),
        image: None,
        points: None,
    }
}

#[test]
fn default_plugin_has_push_t_dp_c_parameter_count() {
    let _g = rng_lock();
    let reg = Registry::with_builtins().unwrap();
    let c = ctx(&reg, dims(20, 2, 16));
    let t: vadf_api::toml::Table = vadf_api::toml::from_str("kind = \"dp-unet\"").unwrap();
    let d = reg.build_denoiser(&c, &t).unwrap();
    assert_eq!(vadf_nn::count_parameters(d.var_store()), 65_783_298);
    let cond = d.encode(&obs(2, 2, 20), false).unwrap();
    assert_eq!(cond.size(), [2, 40]);
}

#[test]
fn config_errors_name_the_key() {
    let _g = rng_lock();
    let reg = Registry::with_builtins().unwrap();
    for (toml, horizon, key) in [
        (
            "kind = \"dp-unet\"\nobs_as_global_cond = false",
            16,
            "obs_as_global_cond",
        ),
        ("kind = \"dp-unet\"", 10, "down_dims"),
        ("kind = \"dp-unet\"\nkernel = 5", 16, "kernel"),
        ("kind = \"dp-unet\"\nkernel_size = 4", 16, "kernel_size"),
        ("kind = \"dp-unet\"\ndown_dims = [12, 24]", 16, "down_dims"),
    ] {
        let c = ctx(&reg, dims(20, 2, horizon));
        let t: vadf_api::toml::Table = vadf_api::toml::from_str(toml).unwrap();
        let e = reg
            .validate(&c, PluginKind::Denoiser, &t)
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.toml") && e.contains(key), "{toml}: {e}");
    }
}

#[test]
fn encode_flattens_the_observation_window() {
    let _g = rng_lock();
    let d = DpUnet::new(&tiny(), &dims(3, 2, 8), Device::Cpu, 0).unwrap();
    let o = obs(4, 2, 3);
    let c = d.encode(&o, false).unwrap();
    assert_eq!(c.size(), [4, 6]);
    assert!(c.get(1).narrow(0, 3, 3).equal(&o.state.get(1).get(1)));
}

#[test]
fn shape_errors_name_the_tensor() {
    let _g = rng_lock();
    let d = DpUnet::new(&tiny(), &dims(3, 2, 8), Device::Cpu, 0).unwrap();
    let name = |e: VadfError| match e {
        VadfError::Shape { tensor, .. } => tensor,
        e => panic!("{e}"),
    };
    assert_eq!(
        name(d.encode(&obs(4, 3, 3), false).unwrap_err()),
        "obs.state"
    );
    let f = (Kind::Float, Device::Cpu);
    let s = Tensor::randn([4, 8, 2], f);
    let t = Tensor::from_slice(&[1i64, 2, 3, 4]);
    let c = Tensor::randn([4, 6], f);
    assert_eq!(d.predict(&s, &t, &c, false).unwrap().size(), [4, 8, 2]);
    assert_eq!(
        name(
            d.predict(&Tensor::randn([4, 9, 2], f), &t, &c, false)
                .unwrap_err()
        ),
        "sample"
    );
    assert_eq!(
        name(d.predict(&s, &t.narrow(0, 0, 2), &c, false).unwrap_err()),
        "timesteps"
    );
    assert_eq!(
        name(
            d.predict(&s, &t.to_kind(Kind::Float), &c, false)
                .unwrap_err()
        ),
        "timesteps"
    );
    assert_eq!(
        name(
            d.predict(&s, &t, &Tensor::randn([4, 5], f), false)
                .unwrap_err()
        ),
        "cond"
    );
}

#[test]
fn same_seed_same_weights() {
    let _g = rng_lock();
    let a = DpUnet::new(&tiny(), &dims(3, 2, 8), Device::Cpu, 5).unwrap();
    let b = DpUnet::new(&tiny(), &dims(3, 2, 8), Device::Cpu, 5).unwrap();
    let c = DpUnet::new(&tiny(), &dims(3, 2, 8), Device::Cpu, 6).unwrap();
    let n = "down_modules.0.0.blocks.0.block.0.weight";
    let w = |d: &DpUnet| d.var_store().variables()[n].shallow_clone();
    assert!(w(&a).equal(&w(&b)));
    assert!(!w(&a).equal(&w(&c)));
}

#[test]
fn dp_weights_through_the_denoiser_match_pytorch() {
    let _g = rng_lock();
    // unet_scale fixture: input 2, global cond 6 (= 2 obs steps x 3), dsed 8, [8, 16], k 5, groups 4
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity");
    let t: Vec<(String, Tensor)> =
        Tensor::read_safetensors(dir.join("unet_scale.safetensors")).unwrap();
    let get = |n: &str| t.iter().find(|(k, _)| k == n).unwrap().1.shallow_clone();
    let cfg = DpUnetConfig {
        diffusion_step_embed_dim: 8,
        down_dims: vec![8, 16],
        kernel_size: 5,
        n_groups: 4,
        cond_predict_scale: true,
        obs_as_global_cond: true,
        image_encoder: None,
    };
    let mut d = DpUnet::new(&cfg, &dims(3, 2, 16), Device::Cpu, 0).unwrap();
    let weights = vadf_nn::strip_prefix(&t, "weights");
    assert!(d.load_dp_state_dict(&weights).unwrap().unused.is_empty());
    let gc = get("input.global_cond");
    let b = gc.size()[0];
    let o = ObsBatch {
        state: gc.reshape([b, 2, 3]),
        image: None,
        points: None,
    };
    let cond = d.encode(&o, false).unwrap();
    let out = d
        .predict(&get("input.sample"), &get("input.timesteps"), &cond, false)
        .unwrap();
    let want = get("expected.output");
    let excess = ((&out - &want).abs() / (want.abs() * 1e-5 + 1e-5))
        .max()
        .double_value(&[]);
    assert!(excess <= 1.0, "off by {excess} tolerances");
}

#[test]
fn trains_on_a_fixed_batch() {
    let _g = rng_lock();
    // A few AdamW steps of the ε-prediction loss on one batch must lower it:
    // gradients reach the VarStore the trait exposes.
    let d = DpUnet::new(&tiny(), &dims(3, 2, 8), Device::Cpu, 1).unwrap();
    let sched = vadf_noise::Ddpm::new(Default::default()).unwrap();
    let mut opt = tch::nn::AdamW::default()
        .build(d.var_store(), 1e-3)
        .unwrap();
    tch::manual_seed(2);
    let f = (Kind::Float, Device::Cpu);
    let x0 = Tensor::rand([16, 8, 2], f) * 2.0 - 1.0;
    let noise = Tensor::randn([16, 8, 2], f);
    let ts = Tensor::randint(100, [16], (Kind::Int64, Device::Cpu));
    let o = obs(16, 2, 3);
    let noisy = sched.add_noise(&x0, &noise, &ts).unwrap();
    let mut losses = vec![];
    for _ in 0..30 {
        let cond = d.encode(&o, true).unwrap();
        let pred = d.predict(&noisy, &ts, &cond, true).unwrap();
        let loss = (pred - &noise).square().mean(Kind::Float);
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    assert!(
        losses[29] < 0.7 * losses[0],
        "loss did not fall: {:.4} -> {:.4}",
        losses[0],
        losses[29]
    );
}
