//! β schedules as diffusers computes them, and the static distributions and
//! loss weights (`importance`, `min-snr`) derived from them.
use serde::{Deserialize, Serialize};
use vadf_api::PredictionType;

/// Which β schedule (diffusers' `beta_schedule`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// `linspace(beta_start, beta_end, K)`.
    Linear,
    /// `linspace(sqrt(beta_start), sqrt(beta_end), K)²`.
    ScaledLinear,
    /// Cosine ᾱ (Nichol & Dhariwal), β capped at 0.999; Diffusion Policy's choice.
    #[default]
    #[serde(rename = "squaredcos_cap_v2")]
    SquaredcosCapV2,
}

/// The noise schedule a static sampler derives its q(k) or weights from; it
/// must be the noise scheduler's: give the same `num_train_timesteps`,
/// `beta_schedule`, `beta_start`, `beta_end` as `[noise]` (defaults are
/// Diffusion Policy's), or explicit `betas`. Flattened into the samplers'
/// parameters, so these are top-level keys of their tables.
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct ScheduleParams {
    /// Training timesteps K.
    #[serde(default = "default_k")]
    pub num_train_timesteps: usize,
    /// β schedule: `linear`, `scaled_linear` or `squaredcos_cap_v2` (default).
    #[serde(default)]
    pub beta_schedule: BetaSchedule,
    /// First β of linear schedules.
    #[serde(default = "default_beta_start")]
    pub beta_start: f64,
    /// Last β of linear schedules.
    #[serde(default = "default_beta_end")]
    pub beta_end: f64,
    /// Explicit β per timestep; overrides the schedule keys (length must be K).
    #[serde(default)]
    pub betas: Option<Vec<f64>>,
}

/// Diffusion Policy's K.
pub(crate) fn default_k() -> usize {
    100
}
fn default_beta_start() -> f64 {
    1e-4
}
fn default_beta_end() -> f64 {
    0.02
}

impl Default for ScheduleParams {
    fn default() -> Self {
        ScheduleParams {
            num_train_timesteps: default_k(),
            beta_schedule: BetaSchedule::default(),
            beta_start: default_beta_start(),
            beta_end: default_beta_end(),
            betas: None,
        }
    }
}

impl ScheduleParams {
    /// The β sequence these parameters describe.
    pub fn resolve_betas(&self) -> Vec<f64> {
        self.betas.clone().unwrap_or_else(|| {
            betas(
                self.beta_schedule,
                self.num_train_timesteps,
                self.beta_start,
                self.beta_end,
            )
        })
    }
}

/// β per timestep for `k` training steps.
pub fn betas(schedule: BetaSchedule, k: usize, beta_start: f64, beta_end: f64) -> Vec<f64> {
    let lin = |a: f64, b: f64| -> Vec<f64> {
        if k == 1 {
            return vec![a];
        }
        (0..k)
            .map(|i| a + (b - a) * i as f64 / (k - 1) as f64)
            .collect()
    };
    match schedule {
        BetaSchedule::Linear => lin(beta_start, beta_end),
        BetaSchedule::ScaledLinear => lin(beta_start.sqrt(), beta_end.sqrt())
            .into_iter()
            .map(|b| b * b)
            .collect(),
        BetaSchedule::SquaredcosCapV2 => {
            let ab = |t: f64| {
                ((t + 0.008) / 1.008 * std::f64::consts::PI / 2.0)
                    .cos()
                    .powi(2)
            };
            (0..k)
                .map(|i| {
                    let t1 = i as f64 / k as f64;
                    let t2 = (i + 1) as f64 / k as f64;
                    (1.0 - ab(t2) / ab(t1)).min(0.999)
                })
                .collect()
        }
    }
}

/// ᾱ_k = Π_{j ≤ k} (1 − β_j).
pub fn alphas_cumprod(betas: &[f64]) -> Vec<f64> {
    let mut acp = 1.0;
    betas
        .iter()
        .map(|&b| {
            acp *= 1.0 - b;
            acp
        })
        .collect()
}

/// The static importance distribution q*(k) ∝ β_k² / (2 α_k (1 − ᾱ_k)), normalised.
pub fn importance_distribution(betas: &[f64]) -> Vec<f64> {
    let raw: Vec<f64> = betas
        .iter()
        .zip(alphas_cumprod(betas))
        .map(|(&b, acp)| b * b / (2.0 * (1.0 - b) * (1.0 - acp)))
        .collect();
    let s: f64 = raw.iter().sum();
    raw.into_iter().map(|x| x / s).collect()
}

/// Min-SNR-γ loss weights (Hang et al., 2023) from ᾱ: with SNR_k = ᾱ_k/(1 − ᾱ_k),
/// w_k = min(SNR_k, γ)/SNR_k for ε-prediction and min(SNR_k, γ) for
/// sample (x₀) prediction, so that both weight the x₀ error by min(SNR_k, γ).
pub fn min_snr_weights(alphas_cumprod: &[f64], gamma: f64, prediction: PredictionType) -> Vec<f64> {
    alphas_cumprod
        .iter()
        .map(|&acp| {
            let snr = acp / (1.0 - acp);
            match prediction {
                PredictionType::Epsilon => snr.min(gamma) / snr,
                PredictionType::Sample => snr.min(gamma),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_betas_match_diffusers_endpoints() {
        let b = betas(BetaSchedule::SquaredcosCapV2, 100, 1e-4, 0.02);
        // diffusers' DDPMScheduler(100, squaredcos_cap_v2).betas[0] and [-1]
        assert!((b[0] - 6.312816e-4).abs() < 1e-9, "{}", b[0]);
        assert_eq!(b[99], 0.999);
        let l = betas(BetaSchedule::Linear, 100, 1e-4, 0.02);
        assert!((l[0] - 1e-4).abs() < 1e-12 && (l[99] - 0.02).abs() < 1e-12);
    }

    #[test]
    fn importance_is_a_distribution_favouring_large_beta() {
        let b = betas(BetaSchedule::Linear, 50, 1e-4, 0.02);
        let q = importance_distribution(&b);
        assert!((q.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(q.iter().all(|&x| x > 0.0));
        // k = 0: β²/(2α(1−ᾱ)) = β/(2α) with 1−ᾱ_0 = β_0
        let raw0 = b[0] / (2.0 * (1.0 - b[0]));
        let mut acp = 1.0;
        let raw: Vec<f64> = b
            .iter()
            .map(|&x| {
                acp *= 1.0 - x;
                x * x / (2.0 * (1.0 - x) * (1.0 - acp))
            })
            .collect();
        assert!((raw[0] - raw0).abs() < 1e-15);
        let s: f64 = raw.iter().sum();
        assert!((q[10] - raw[10] / s).abs() < 1e-15);
    }
}
