//! `kim`: an adaptive timestep sampler after Kim et al. (CVPR 2025, arXiv
//! 2411.09998, "Adaptive Non-Uniform Timestep Sampling for Diffusion Model
//! Training"): π learned by policy gradient, rewarded by how fast the loss
//! at the drawn timesteps decreases. See the crate README for what differs
//! from the paper.
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Tensor};
use vadf_api::{rng::Rng, ComponentState, Result, TimestepSampler, TrainProgress};

use crate::policy::{coefficients, Reduction, SoftmaxPolicy};
use crate::schedule::default_k;
use crate::stats::{momentum_error, RunningStats};
use crate::timestep::{check_state_k, check_timesteps};
use crate::{check_losses, AlnError};

/// Parameters of `kim`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct KimParams {
    /// Training timesteps K.
    #[serde(default = "default_k")]
    pub num_train_timesteps: usize,
    /// Bands of consecutive timesteps sharing one logit and one loss
    /// estimate (K gives one per timestep).
    #[serde(default = "default_bins")]
    pub bins: usize,
    /// Entropy bonus λ: the fixed point is π(k) ∝ exp(D_j/(ℓ̄ λ)), D_j the
    /// loss decrease per step of k's band and ℓ̄ the mean loss, so a band
    /// losing λ·ℓ̄ more per step than another gets e times its probability.
    #[serde(default = "default_lambda")]
    pub entropy_coef: f64,
    /// Learning rate of the sampler's own Adam (the official code's policy lr).
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Momentum of the band's running loss (per loss seen) and of its rate
    /// of decrease (per update that sees the band).
    #[serde(default = "default_momentum")]
    pub momentum: f64,
}

fn default_bins() -> usize {
    10
}
fn default_lambda() -> f64 {
    1e-2
}
fn default_lr() -> f64 {
    1e-2
}
fn default_momentum() -> f64 {
    0.99
}

impl Default for KimParams {
    fn default() -> Self {
        KimParams {
            num_train_timesteps: default_k(),
            bins: default_bins(),
            entropy_coef: default_lambda(),
            lr: default_lr(),
            momentum: default_momentum(),
        }
    }
}

/// π over K: one logit θ_j per band j, π(k) = softmax(θ)_j / |band j| (uniform
/// inside a band). Each update observes the batch's losses into the band's
/// running loss L_j, turns the change of L_j since the band's previous
/// update into a rate of decrease per optimiser step,
/// d = (L_j,before − L_j,after)/(steps since), smoothed into D_j, rewards each
/// sample with r_b = (D_j(b) − mean_b D)/ℓ̄ (ℓ̄ the batch's mean loss; the
/// mean is a baseline) and takes one Adam step on
/// `mean_b(−r_b log π(k_b)) − λ H(π)`.
pub struct KimSampler {
    params: KimParams,
    policy: SoftmaxPolicy<nn::Func<'static>>,
    /// Band of each timestep.
    band: Vec<usize>,
    /// Running loss L_j per band.
    level: RunningStats,
    /// Running rate of decrease D_j per band.
    rate: RunningStats,
    /// Step of each band's last update (−1: never seen).
    last_seen: Vec<i64>,
}

impl std::fmt::Debug for KimSampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KimSampler")
            .field("params", &self.params)
            .finish_non_exhaustive()
    }
}

impl KimSampler {
    /// Builds the sampler with π uniform (θ = 0).
    pub fn new(params: KimParams) -> Result<Self> {
        let (k, bins) = (params.num_train_timesteps, params.bins);
        if k == 0 || bins == 0 || bins > k {
            return Err(AlnError::BadInput(format!(
                "kim: need 1 <= bins <= num_train_timesteps; got bins {bins}, num_train_timesteps {k}"
            ))
            .into());
        }
        if let Some(e) = momentum_error(params.momentum) {
            return Err(AlnError::BadInput(format!("kim: momentum {e}")).into());
        }
        let band: Vec<usize> = (0..k).map(|t| t * bins / k).collect();
        let mut width = vec![0usize; bins];
        for &j in &band {
            width[j] += 1;
        }
        let vs = nn::VarStore::new(Device::Cpu);
        let theta = vs.root().zeros("theta", &[bins as i64]);
        // logit_k = θ_j − ln|band j|, so that softmax over K is softmax(θ)_j / |band j|
        let offset: Vec<f32> = band.iter().map(|&j| -(width[j] as f32).ln()).collect();
        let offset = Tensor::from_slice(&offset);
        let net = nn::func(move |idx| theta.index_select(0, idx) + &offset);
        let idx = Tensor::from_slice(&band.iter().map(|&j| j as i64).collect::<Vec<_>>());
        Ok(KimSampler {
            policy: SoftmaxPolicy::new(vs, net, idx, params.lr),
            band,
            level: RunningStats::new(bins, params.momentum),
            rate: RunningStats::new(bins, params.momentum),
            last_seen: vec![-1; bins],
            params,
        })
    }

    /// The current π as `f64`.
    pub fn probs(&self) -> &[f64] {
        self.policy.probs()
    }

    /// The running rate of loss decrease per optimiser step of each band.
    pub fn decrease_rates(&self) -> Vec<f64> {
        (0..self.params.bins).map(|j| self.rate.mean(j)).collect()
    }
}

impl TimestepSampler for KimSampler {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        Ok((0..batch_size)
            .map(|_| self.policy.draw(rng.random::<f64>()))
            .collect())
    }

    fn update(&mut self, ts: &[i64], losses: &[f32], progress: TrainProgress) -> Result<()> {
        check_timesteps(ts, self.params.num_train_timesteps)?;
        check_losses(losses, ts.len(), "kim timestep sampler")?;
        if ts.is_empty() {
            return Ok(());
        }
        let step = progress.step as i64;
        let mut before: Vec<Option<f64>> = vec![None; self.params.bins];
        for (&t, &l) in ts.iter().zip(losses) {
            let j = self.band[t as usize];
            if before[j].is_none() {
                before[j] = Some(self.level.mean(j));
            }
            self.level.observe(j, l as f64);
        }
        for (j, b) in before.iter().enumerate() {
            let Some(b) = b else { continue };
            if self.last_seen[j] >= 0 {
                let dt = (step - self.last_seen[j]).max(1) as f64;
                self.rate.observe(j, (b - self.level.mean(j)) / dt);
            }
            self.last_seen[j] = step;
        }
        // r_b = (D_j(b) − mean_b D)/ℓ̄: the band's decrease rate relative to
        // the batch's mean loss, less the batch mean (a baseline)
        let rates: Vec<f64> = ts
            .iter()
            .map(|&t| self.rate.mean(self.band[t as usize]))
            .collect();
        let n = ts.len() as f64;
        let base = rates.iter().sum::<f64>() / n;
        let scale = losses.iter().map(|&l| l as f64).sum::<f64>() / n + 1e-8;
        let rewards: Vec<f64> = rates.iter().map(|d| (d - base) / scale).collect();
        let c = coefficients(
            ts,
            &rewards,
            self.params.num_train_timesteps,
            Reduction::Mean,
        );
        self.policy.step(&c, self.params.entropy_coef)?;
        Ok(())
    }

    fn distribution(&self) -> Vec<f32> {
        self.probs().iter().map(|&x| x as f32).collect()
    }

    fn save_state(&self) -> Result<ComponentState> {
        let json = serde_json::json!({
            "kind": "kim",
            "num_train_timesteps": self.params.num_train_timesteps,
            "bins": self.params.bins,
        });
        let mut extra = self.level.state_tensors("level");
        extra.extend(self.rate.state_tensors("rate"));
        extra.push(("last_seen".into(), Tensor::from_slice(&self.last_seen)));
        Ok(self.policy.save(json, extra))
    }

    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_k(&state.json, "kim", self.params.num_train_timesteps)?;
        let bins = self.params.bins;
        let found = state.json.get("bins").and_then(|v| v.as_u64());
        if found != Some(bins as u64) {
            return Err(AlnError::State(format!(
                "kim `bins`: this run has {bins}, the checkpoint {found:?}"
            ))
            .into());
        }
        let last: Vec<i64> = state
            .tensors
            .iter()
            .find(|(n, _)| n == "last_seen")
            .map(|(_, t)| Vec::<i64>::try_from(&t.view([-1])))
            .transpose()
            .map_err(AlnError::from)?
            .filter(|v| v.len() == bins)
            .ok_or_else(|| {
                AlnError::State(format!("kim: `last_seen` of {bins} bands is missing"))
            })?;
        self.level.load("level", &state.tensors)?;
        self.rate.load("rate", &state.tensors)?;
        self.policy.load(state)?;
        self.last_seen = last;
        Ok(())
    }
}
