//! Test-only components: a tiny MLP denoiser and a synthetic dataset (the
//! noise scheduler is vadf-noise's `ddpm`).
#![allow(dead_code)]
use tch::{nn, nn::Module, Device, Kind, Tensor};
use vadf_aln::{AlnParams, AlnReweight, AlnReweightParams, AlnSampler};
use vadf_api::{Denoiser, EpisodeBuffer, ObsBatch, PolicyDims, Result};
use vadf_runtime::trainer::{RunSpec, TrainOptions, TrainParts};

/// Training timesteps of the test runs.
pub const K: usize = 20;

pub fn dims() -> PolicyDims {
    PolicyDims {
        state_dim: 2,
        action_dim: 2,
        horizon: 8,
        n_obs_steps: 2,
        n_action_steps: 4,
        image_size: None,
        n_points: None,
        state_indices: None,
    }
}

/// Sinusoidal embedding of float timesteps `[B]` → `[B, dim]`.
fn temb(t: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let f = (Tensor::arange(half, (Kind::Float, t.device()))
        * (-(10000f64.ln()) / (half - 1) as f64))
        .exp();
    let a = t.to_kind(Kind::Float).unsqueeze(1) * f.unsqueeze(0);
    Tensor::cat(&[a.sin(), a.cos()], 1)
}

#[derive(Debug)]
pub struct MlpDenoiser {
    vs: nn::VarStore,
    l0: nn::Linear,
    l1: nn::Linear,
    l2: nn::Linear,
    dims: PolicyDims,
}

impl MlpDenoiser {
    pub fn new(dims: PolicyDims, hidden: i64, seed: i64) -> Self {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let r = vs.root();
        let x = (dims.horizon * dims.action_dim) as i64;
        let c = (dims.n_obs_steps * dims.state_dim) as i64;
        let l0 = nn::linear(&r / "l0", x + c + 16, hidden, Default::default());
        let l1 = nn::linear(&r / "l1", hidden, hidden, Default::default());
        let l2 = nn::linear(&r / "l2", hidden, x, Default::default());
        MlpDenoiser {
            vs,
            l0,
            l1,
            l2,
            dims,
        }
    }
}

impl Denoiser for MlpDenoiser {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    fn encode(&self, obs: &ObsBatch, _train: bool) -> Result<Tensor> {
        Ok(obs.state.flatten(1, -1))
    }
    fn predict(&self, sample: &Tensor, t: &Tensor, cond: &Tensor, _train: bool) -> Result<Tensor> {
        let b = sample.size()[0];
        let x = Tensor::cat(
            &[sample.flatten(1, -1), temb(t, 16), cond.shallow_clone()],
            1,
        );
        let h = self.l0.forward(&x).mish();
        let h = self.l1.forward(&h).mish();
        Ok(self
            .l2
            .forward(&h)
            .view([b, self.dims.horizon as i64, self.dims.action_dim as i64]))
    }
}

/// vadf-noise's DDPM with Diffusion Policy's defaults and `k` training steps.
pub fn ddpm(k: usize) -> vadf_noise::Ddpm {
    vadf_noise::Ddpm::new(vadf_noise::DdpmConfig {
        num_train_timesteps: k,
        ..Default::default()
    })
    .unwrap()
}

/// `n` episodes of a circular motion; actions = the next state. Episodes in
/// `noisy` get large random jitter on their actions.
pub fn dataset(n: usize, len: usize, noisy: &[usize]) -> EpisodeBuffer {
    use rand::Rng as _;
    let mut rng = vadf_api::rng::seeded(77);
    let mut b = EpisodeBuffer {
        state_dim: 2,
        action_dim: 2,
        ..Default::default()
    };
    for e in 0..n {
        let phase = e as f32 * 0.7;
        let pos = |t: usize| {
            let a = phase + t as f32 * 0.2;
            vec![a.cos() * 3.0, a.sin() * 3.0 + 1.0]
        };
        let states: Vec<Vec<f32>> = (0..len).map(pos).collect();
        let actions: Vec<Vec<f32>> = (0..len)
            .map(|t| {
                let mut a = pos(t + 1);
                if noisy.contains(&e) {
                    for v in &mut a {
                        *v += rng.random_range(-2.5f32..2.5);
                    }
                }
                a
            })
            .collect();
        b.push_episode(&states, &actions).unwrap();
    }
    b
}

// ------------------------------------------------------------ test plugins
// Registered in the test binaries only, so `vadf_runtime::train::train` and
// `Policy::load` can be exercised through the registry.
mod plugins {
    use super::*;
    use serde::Deserialize;
    use vadf_api::{BuildContext, Constructor, Dataset, PluginEntry};

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct MlpP {
        hidden: i64,
        #[serde(default)]
        init_seed: i64,
    }
    fn build_mlp(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn Denoiser>> {
        let p: MlpP = ctx.parse(t)?;
        Ok(Box::new(MlpDenoiser::new(
            ctx.policy.clone(),
            p.hidden,
            p.init_seed,
        )))
    }
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct CirclesP {
        episodes: usize,
        len: usize,
        #[serde(default)]
        noisy: Vec<usize>,
    }
    struct Circles(CirclesP);
    impl Dataset for Circles {
        fn describe(&self) -> String {
            "test circles".into()
        }
        fn load(&self) -> Result<EpisodeBuffer> {
            Ok(dataset(self.0.episodes, self.0.len, &self.0.noisy))
        }
    }
    fn build_circles(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn Dataset>> {
        Ok(Box::new(Circles(ctx.parse(t)?)))
    }
    fn ok(_: &BuildContext, _: &toml::Table) -> Result<()> {
        Ok(())
    }
    vadf_api::inventory::submit! { PluginEntry { name: "test-mlp", description: "test MLP",
    validate: ok, build: Constructor::Denoiser(build_mlp) } }
    vadf_api::inventory::submit! { PluginEntry { name: "test-circles", description: "test data",
    validate: ok, build: Constructor::Dataset(build_circles) } }
}

/// An MLP denoiser with ALN timesteps and re-weighting on 8 synthetic episodes.
pub fn aln_parts(hidden: i64, init_seed: i64) -> TrainParts {
    TrainParts {
        denoiser: Box::new(MlpDenoiser::new(dims(), hidden, init_seed)),
        noise: Box::new(ddpm(K)),
        timestep_sampler: Box::new(
            AlnSampler::new(
                AlnParams {
                    num_train_timesteps: K,
                    hidden: 16,
                    embed_dim: 8,
                    warmup_steps: 3,
                    entropy_coef: 1.0,
                    debias: true,
                    ..Default::default()
                },
                5,
            )
            .unwrap(),
        ),
        episode_sampler: Box::new(AlnReweight::new(AlnReweightParams::default())),
        data: dataset(8, 24, &[]),
        dims: dims(),
        device: tch::Device::Cpu,
    }
}

/// Batch 8, warm-up 3, clipping, validation every 4, checkpoints every 6.
pub fn opts(steps: usize) -> TrainOptions {
    TrainOptions {
        steps,
        batch_size: 8,
        lr: 1e-3,
        warmup_steps: 3,
        grad_clip: Some(1.0),
        val_ratio: 0.25,
        val_every: 4,
        checkpoint_every: 6,
        log_every: 2,
        seed: 9,
        progress: false,
        ..Default::default()
    }
}

/// Writes into `dir` (resuming from `resume`).
pub fn run_spec(dir: &std::path::Path, resume: Option<std::path::PathBuf>) -> RunSpec {
    RunSpec {
        run_dir: dir.to_path_buf(),
        config_toml: "[train]\nsteps = 12\n".into(),
        resume,
    }
}
