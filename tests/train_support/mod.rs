//! Test-only components: a tiny MLP denoiser, a minimal DDPM scheduler and a
//! synthetic dataset. (The real backbones and `vadf-noise` live in their own crates.)
#![allow(dead_code)]
use tch::{nn, nn::Module, Device, Kind, Tensor};
use vadf_api::{
    Denoiser, EpisodeBuffer, NoiseScheduler, ObsBatch, PolicyDims, PredictionType, Result,
    VadfError,
};

pub fn dims() -> PolicyDims {
    PolicyDims {
        state_dim: 2,
        action_dim: 2,
        horizon: 8,
        n_obs_steps: 2,
        n_action_steps: 4,
        image_size: None,
        n_points: None,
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

/// DDPM with linear betas, ε prediction, fixed_small variance, clip_sample.
pub struct MiniDdpm {
    k: usize,
    betas: Vec<f64>,
    acp: Vec<f64>,
}

impl MiniDdpm {
    pub fn new(k: usize) -> Self {
        let betas: Vec<f64> = (0..k)
            .map(|i| 1e-4 + (0.2 - 1e-4) * i as f64 / (k - 1) as f64)
            .collect();
        let mut a = 1.0;
        let acp = betas
            .iter()
            .map(|b| {
                a *= 1.0 - b;
                a
            })
            .collect();
        MiniDdpm { k, betas, acp }
    }
}

impl NoiseScheduler for MiniDdpm {
    fn num_train_timesteps(&self) -> usize {
        self.k
    }
    fn prediction_type(&self) -> PredictionType {
        PredictionType::Epsilon
    }
    fn betas(&self) -> &[f64] {
        &self.betas
    }
    fn alphas_cumprod(&self) -> &[f64] {
        &self.acp
    }
    fn add_noise(&self, x0: &Tensor, eps: &Tensor, t: &Tensor) -> Result<Tensor> {
        let acp = Tensor::from_slice(&self.acp)
            .to_kind(Kind::Float)
            .to_device(x0.device());
        let a = acp.index_select(0, t).view([-1, 1, 1]);
        Ok(&a.sqrt() * x0 + (a.neg() + 1.0).sqrt() * eps)
    }
    fn timesteps(&self, n: usize) -> Result<Vec<i64>> {
        if n == 0 || n > self.k {
            return Err(VadfError::invalid(
                "n_denoise_steps",
                format!("{n} not in 1..={}", self.k),
            ));
        }
        let r = self.k / n;
        Ok((0..n).rev().map(|i| (i * r) as i64).collect())
    }
    fn step(
        &self,
        eps: &Tensor,
        t: i64,
        x: &Tensor,
        n: usize,
        vn: Option<&Tensor>,
    ) -> Result<Tensor> {
        let r = (self.k / n) as i64;
        let prev = t - r;
        let at = self.acp[t as usize];
        let ap = if prev >= 0 {
            self.acp[prev as usize]
        } else {
            1.0
        };
        let beta_t = 1.0 - at / ap;
        let x0 = ((x - eps * (1.0 - at).sqrt()) / at.sqrt()).clamp(-1.0, 1.0);
        let c0 = ap.sqrt() * beta_t / (1.0 - at);
        let ct = (1.0 - beta_t).sqrt() * (1.0 - ap) / (1.0 - at);
        let mut out = x0 * c0 + x * ct;
        if t > 0 {
            let var = ((1.0 - ap) / (1.0 - at) * beta_t).max(1e-20);
            let vn = vn.ok_or_else(|| VadfError::invalid("variance_noise", "required"))?;
            out = out + vn * var.sqrt();
        }
        Ok(out)
    }
    fn needs_variance_noise(&self) -> bool {
        true
    }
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
// Registered in the test binaries only, so `train_from_composition` and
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
    struct DdpmP {
        num_train_timesteps: usize,
    }
    fn build_ddpm(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn NoiseScheduler>> {
        let p: DdpmP = ctx.parse(t)?;
        Ok(Box::new(MiniDdpm::new(p.num_train_timesteps)))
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
    vadf_api::inventory::submit! { PluginEntry { name: "test-ddpm", description: "test DDPM",
    validate: ok, build: Constructor::NoiseScheduler(build_ddpm) } }
    vadf_api::inventory::submit! { PluginEntry { name: "test-circles", description: "test data",
    validate: ok, build: Constructor::Dataset(build_circles) } }
}
