//! `min-snr`: uniform timesteps with Min-SNR-γ loss weights (Hang et al.,
//! 2023, "Efficient Diffusion Training via Min-SNR Weighting Strategy").
use serde::{Deserialize, Serialize};
use vadf_api::{rng::Rng, ComponentState, PredictionType, Result, TimestepSampler, TrainProgress};

use crate::schedule::{alphas_cumprod, min_snr_weights, ScheduleParams};
use crate::timestep::{check_state_k, check_timesteps, UniformTimesteps};
use crate::{check_losses, AlnError};

/// Parameters of `min-snr`: the noise schedule (top-level keys, as for
/// `importance`), γ and what the model predicts.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MinSnrParams {
    /// The noise scheduler's β schedule.
    #[serde(flatten)]
    pub schedule: ScheduleParams,
    /// γ, the SNR at which the weight is clamped (paper: 5).
    #[serde(default = "default_gamma")]
    pub gamma: f64,
    /// The noise scheduler's `prediction_type`: `epsilon` (default) or `sample`.
    #[serde(default)]
    pub prediction_type: PredictionType,
}

fn default_gamma() -> f64 {
    5.0
}

impl Default for MinSnrParams {
    fn default() -> Self {
        MinSnrParams {
            schedule: ScheduleParams::default(),
            gamma: default_gamma(),
            prediction_type: PredictionType::default(),
        }
    }
}

/// k ~ U{0, …, K−1} with loss weight w_k = min(SNR_k, γ)/SNR_k (ε-prediction)
/// or min(SNR_k, γ) (sample prediction), SNR_k = ᾱ_k/(1 − ᾱ_k): both weight
/// the x₀ error by min(SNR_k, γ), so the low-noise timesteps, whose SNR is
/// large, no longer dominate the gradient. Nothing is learned.
#[derive(Debug, Clone)]
pub struct MinSnrSampler {
    uniform: UniformTimesteps,
    weights: Vec<f64>,
}

impl MinSnrSampler {
    /// From ᾱ of each training timestep (e.g. `NoiseScheduler::alphas_cumprod`).
    pub fn new(alphas_cumprod: &[f64], gamma: f64, prediction: PredictionType) -> Result<Self> {
        if alphas_cumprod.is_empty() || alphas_cumprod.iter().any(|&a| !(a > 0.0 && a < 1.0)) {
            return Err(AlnError::BadInput(
                "min-snr: ᾱ must be non-empty and each in (0, 1)".into(),
            )
            .into());
        }
        if !(gamma > 0.0 && gamma.is_finite()) {
            return Err(AlnError::BadInput(format!("min-snr: γ = {gamma}; it must be > 0")).into());
        }
        Ok(MinSnrSampler {
            uniform: UniformTimesteps::new(alphas_cumprod.len()),
            weights: min_snr_weights(alphas_cumprod, gamma, prediction),
        })
    }

    /// From the parameters' schedule.
    pub fn from_params(p: &MinSnrParams) -> Result<Self> {
        Self::new(
            &alphas_cumprod(&p.schedule.resolve_betas()),
            p.gamma,
            p.prediction_type,
        )
    }

    /// From a noise scheduler's ᾱ and prediction type, so the two cannot disagree.
    pub fn from_scheduler(noise: &dyn vadf_api::NoiseScheduler, gamma: f64) -> Result<Self> {
        Self::new(noise.alphas_cumprod(), gamma, noise.prediction_type())
    }

    /// The weight of each timestep.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
}

impl TimestepSampler for MinSnrSampler {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        self.uniform.sample(batch_size, rng)
    }
    fn loss_weights(&self, ts: &[i64]) -> Vec<f32> {
        ts.iter()
            .map(|&t| self.weights[t as usize] as f32)
            .collect()
    }
    fn update(&mut self, ts: &[i64], losses: &[f32], _: TrainProgress) -> Result<()> {
        check_timesteps(ts, self.weights.len())?;
        check_losses(losses, ts.len(), "min-snr timestep sampler")?;
        Ok(())
    }
    fn distribution(&self) -> Vec<f32> {
        self.uniform.distribution()
    }
    fn save_state(&self) -> Result<ComponentState> {
        Ok(ComponentState {
            json: serde_json::json!({ "kind": "min-snr", "num_train_timesteps": self.weights.len() }),
            tensors: vec![],
        })
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_k(&state.json, "min-snr", self.weights.len())?;
        Ok(())
    }
}
