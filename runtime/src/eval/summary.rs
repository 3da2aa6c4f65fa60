//! Evaluation statistics over many episodes: the columns of the paper's
//! tables (success with its Wilson interval, early success, mean N_d,
//! latency of the policy and of the scheduler, frequency, speedup).
use serde::{Deserialize, Serialize};

use super::interval::wilson;
use crate::rollout::EpisodeRecord;

/// Mean, sample standard deviation (n − 1) and count: the one such summary
/// of reports and benchmarks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (0 for fewer than two values).
    pub std: f64,
    /// How many values.
    #[serde(default)]
    pub n: usize,
}

impl MeanStd {
    /// Of a list of values (0 ± 0 when empty).
    pub fn of(values: &[f64]) -> Self {
        Self::nonempty(values).unwrap_or_default()
    }

    /// Of a list of values; `None` when empty.
    pub fn nonempty(values: &[f64]) -> Option<Self> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Some(MeanStd { mean, std, n })
    }
}

impl std::fmt::Display for MeanStd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = f.precision().unwrap_or(3);
        write!(f, "{:.p$} ± {:.p$}", self.mean, self.std)
    }
}

/// Aggregates of one configuration (schedule × noise scheduler) over episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Row label, e.g. `DDPM fixed`.
    pub label: String,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Episodes that succeeded.
    #[serde(default)]
    pub successes: usize,
    /// Fraction of episodes that succeeded.
    pub success_rate: f64,
    /// Wilson's 95% interval of the success rate.
    #[serde(default)]
    pub success_ci: [f64; 2],
    /// Fraction that succeeded within the first half of the step limit.
    pub early_success_rate: f64,
    /// Mean denoising steps per chunk, over all chunks.
    pub mean_denoise_steps: f64,
    /// Mean executed actions per chunk.
    pub mean_action_steps: f64,
    /// Policy latency per chunk, milliseconds (mean ± std over chunks).
    pub chunk_latency_ms: MeanStd,
    /// Policy time per episode, milliseconds (mean ± std over episodes).
    pub episode_latency_ms: MeanStd,
    /// Scheduler time on the control thread per chunk, milliseconds (mean ±
    /// std over chunks): `plan` and the chunk's `observe` calls, where a
    /// blocking stage oracle classifies.
    #[serde(default)]
    pub scheduler_ms: MeanStd,
    /// Control-thread time per episode (policy + scheduler), milliseconds.
    #[serde(default)]
    pub control_ms: MeanStd,
    /// Chunks per episode (mean).
    #[serde(default)]
    pub chunks_per_episode: f64,
    /// Chunks per second of policy time (1 / mean chunk latency).
    pub chunk_hz: f64,
    /// Executed actions per second of policy time.
    pub action_hz: f64,
    /// Control steps per episode (mean).
    pub mean_steps: f64,
    /// Baseline chunk latency / this chunk latency (the paper's speedup), once compared.
    pub speedup: Option<f64>,
    /// Baseline control-thread time per episode / this one, once compared.
    pub episode_speedup: Option<f64>,
}

impl EvalSummary {
    /// Summarises episodes under a label.
    pub fn from_episodes(label: impl Into<String>, episodes: &[EpisodeRecord]) -> Self {
        let n = episodes.len().max(1) as f64;
        let chunks: Vec<_> = episodes.iter().flat_map(|e| e.chunks.iter()).collect();
        let nc = chunks.len().max(1) as f64;
        let lat: Vec<f64> = chunks.iter().map(|c| c.latency_ms).collect();
        let chunk_latency_ms = MeanStd::of(&lat);
        let total_ms: f64 = lat.iter().sum();
        let executed: usize = episodes.iter().map(|e| e.steps).sum();
        let successes = episodes.iter().filter(|e| e.success).count();
        let per_episode = |f: &dyn Fn(&EpisodeRecord) -> f64| {
            MeanStd::of(&episodes.iter().map(f).collect::<Vec<_>>())
        };
        EvalSummary {
            label: label.into(),
            episodes: episodes.len(),
            successes,
            success_rate: successes as f64 / n,
            success_ci: wilson(successes, episodes.len()),
            early_success_rate: episodes.iter().filter(|e| e.early_success).count() as f64 / n,
            mean_denoise_steps: chunks.iter().map(|c| c.n_denoise_steps as f64).sum::<f64>() / nc,
            mean_action_steps: chunks.iter().map(|c| c.n_action_steps as f64).sum::<f64>() / nc,
            chunk_latency_ms,
            episode_latency_ms: per_episode(&|e| e.inference_ms()),
            scheduler_ms: MeanStd::of(&chunks.iter().map(|c| c.scheduler_ms).collect::<Vec<_>>()),
            control_ms: per_episode(&|e| e.control_ms()),
            chunks_per_episode: chunks.len() as f64 / n,
            chunk_hz: if chunk_latency_ms.mean > 0.0 {
                1e3 / chunk_latency_ms.mean
            } else {
                0.0
            },
            action_hz: if total_ms > 0.0 {
                executed as f64 * 1e3 / total_ms
            } else {
                0.0
            },
            mean_steps: executed as f64 / n,
            speedup: None,
            episode_speedup: None,
        }
    }

    /// Fills the speedup columns against a baseline row.
    pub fn compare_to(&mut self, baseline: &EvalSummary) {
        if self.chunk_latency_ms.mean > 0.0 {
            self.speedup = Some(baseline.chunk_latency_ms.mean / self.chunk_latency_ms.mean);
        }
        if self.control_ms.mean > 0.0 {
            self.episode_speedup = Some(baseline.control_ms.mean / self.control_ms.mean);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::ChunkRecord;

    fn ep(success: bool, early: bool, chunks: &[(usize, f64)]) -> EpisodeRecord {
        EpisodeRecord {
            seed: 0,
            success,
            early_success: early,
            steps: chunks.len() * 8,
            max_reward: 1.0,
            chunks: chunks
                .iter()
                .map(|&(nd, ms)| ChunkRecord {
                    step: 0,
                    stage: None,
                    true_stage: None,
                    n_action_steps: 8,
                    n_denoise_steps: nd,
                    latency_ms: ms,
                    scheduler_ms: 1.0,
                    stall_ms: 0.0,
                    skipped_actions: 0,
                    note: None,
                })
                .collect(),
        }
    }

    #[test]
    fn summary_columns() {
        let base = EvalSummary::from_episodes(
            "ddpm",
            &[
                ep(true, true, &[(100, 10.0), (100, 10.0)]),
                ep(false, false, &[(100, 10.0)]),
            ],
        );
        assert!((base.success_rate - 0.5).abs() < 1e-12);
        assert!((base.mean_denoise_steps - 100.0).abs() < 1e-12);
        assert!((base.chunk_hz - 100.0).abs() < 1e-9);
        let mut fast =
            EvalSummary::from_episodes("hvts", &[ep(true, true, &[(25, 2.5), (40, 4.0)])]);
        fast.compare_to(&base);
        assert!((fast.speedup.unwrap() - 10.0 / 3.25).abs() < 1e-9);
        // Per episode: control-thread time, policy + 1 ms of scheduler per chunk.
        let base_control = (22.0 + 11.0) / 2.0;
        assert!((fast.episode_speedup.unwrap() - base_control / 8.5).abs() < 1e-9);
        assert_eq!((fast.success_rate, fast.successes), (1.0, 1));
        assert_eq!((base.successes, base.chunks_per_episode), (1, 1.5));
        assert_eq!(base.success_ci, wilson(1, 2));
        assert_eq!(base.scheduler_ms.mean, 1.0);
    }

    #[test]
    fn mean_std() {
        let m = MeanStd::of(&[1.0, 2.0, 3.0]);
        assert_eq!((m.mean, m.n), (2.0, 3));
        assert!((m.std - 1.0).abs() < 1e-12);
        assert_eq!(format!("{m:.1}"), "2.0 ± 1.0");
        let s = MeanStd::nonempty(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        // sample variance: (2.25 + 0.25 + 0.25 + 2.25) / 3 = 5/3
        assert!((s.std - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(format!("{s:.2}"), "2.50 ± 1.29");
        let one = MeanStd::nonempty(&[7.0]).unwrap();
        assert_eq!((one.mean, one.std, one.n), (7.0, 0.0, 1));
        assert!(MeanStd::nonempty(&[]).is_none());
        assert_eq!(MeanStd::of(&[]), MeanStd::default());
    }
}
