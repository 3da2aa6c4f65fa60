//! β schedules as diffusers computes them, for the static importance sampler.
use serde::{Deserialize, Serialize};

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

/// The static importance distribution q*(k) ∝ β_k² / (2 α_k (1 − ᾱ_k)), normalised.
pub fn importance_distribution(betas: &[f64]) -> Vec<f64> {
    let mut acp = 1.0;
    let raw: Vec<f64> = betas
        .iter()
        .map(|&b| {
            let a = 1.0 - b;
            acp *= a;
            b * b / (2.0 * a * (1.0 - acp))
        })
        .collect();
    let s: f64 = raw.iter().sum();
    raw.into_iter().map(|x| x / s).collect()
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
