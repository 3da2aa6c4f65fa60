//! `vadf bench`: timings measured side by side in one run, reported as ratios.
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};
use vadf_api::{Denoiser, NoiseScheduler, ObsBatch, Result};

use crate::Composition;

/// Median wall time of `f` over `iters` runs after `warmup` runs, milliseconds.
pub fn median_ms(warmup: usize, iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..warmup {
        f()?;
    }
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        f()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(times[times.len() / 2])
}

/// One timed case of the denoiser benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Case name, e.g. `forward b=1` or `chunk ddpm-100`.
    pub case: String,
    /// Median milliseconds, this runtime.
    pub rust_ms: f64,
    /// Median milliseconds, PyTorch eager, when it ran.
    pub torch_ms: Option<f64>,
}

impl Timing {
    /// rust / torch (below 1: faster than PyTorch).
    pub fn ratio(&self) -> Option<f64> {
        self.torch_ms.map(|t| self.rust_ms / t)
    }
}

/// Random observations and a sample for a backbone's shapes.
pub fn random_inputs(comp: &Composition, batch: i64) -> (ObsBatch, Tensor) {
    let p = &comp.config.policy;
    let opts = (Kind::Float, tch::Device::Cpu);
    let obs = ObsBatch {
        state: Tensor::randn([batch, p.n_obs_steps as i64, p.state_dim as i64], opts),
        image: None,
        points: None,
    };
    let sample = Tensor::randn([batch, p.horizon as i64, p.action_dim as i64], opts);
    (obs, sample)
}

/// Forward latency of the denoiser at a batch size.
pub fn time_forward(
    comp: &Composition,
    denoiser: &dyn Denoiser,
    batch: i64,
    iters: usize,
) -> Result<f64> {
    let _guard = tch::no_grad_guard();
    let (obs, sample) = random_inputs(comp, batch);
    let t = Tensor::full([batch], 10, (Kind::Int64, tch::Device::Cpu));
    median_ms(3, iters, || {
        let cond = denoiser.encode(&obs, false)?;
        denoiser.predict(&sample, &t, &cond, false).map(|_| ())
    })
}

/// Latency of producing one chunk with `n_d` reverse steps (batch 1).
pub fn time_chunk(
    comp: &Composition,
    denoiser: &dyn Denoiser,
    noise: &dyn NoiseScheduler,
    n_d: usize,
    iters: usize,
) -> Result<f64> {
    let _guard = tch::no_grad_guard();
    let (obs, sample) = random_inputs(comp, 1);
    let steps = noise.timesteps(n_d)?;
    median_ms(1, iters, || {
        let cond = denoiser.encode(&obs, false)?;
        let mut x = sample.shallow_clone();
        for &k in &steps {
            let t = Tensor::full([1], k, (Kind::Int64, tch::Device::Cpu));
            let out = denoiser.predict(&x, &t, &cond, false)?;
            let z = noise.needs_variance_noise().then(|| Tensor::randn_like(&x));
            x = noise.step(&out, k, &x, n_d, z.as_ref())?;
        }
        Ok(())
    })
}
