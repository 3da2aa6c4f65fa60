//! What training reports: a `metrics.jsonl` line, the run summary, and the
//! mean loss per timestep bucket.
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// One metrics line (`metrics.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsLine {
    /// Steps done.
    pub step: usize,
    /// Mean weighted training loss over the steps since the last line.
    pub loss: f64,
    /// Validation loss, on lines where it was computed.
    pub val_loss: Option<f64>,
    /// Learning rate of the last step.
    pub lr: f64,
    /// Entropy of π(k) (nats; ln K is uniform).
    pub sampler_entropy: f64,
    /// Mean wall time per step since the last line, milliseconds.
    pub step_time_ms: f64,
}

/// What a run returns (also written as `summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    /// Steps done in total (including those before a resume).
    pub steps: usize,
    /// The step this invocation started from (0 unless resumed).
    pub start_step: usize,
    /// Weighted training loss of every step this invocation ran.
    pub losses: Vec<f32>,
    /// Mean loss of the last `log_every` steps.
    pub final_loss: f64,
    /// `(step, loss)` of every validation.
    pub val_losses: Vec<(usize, f64)>,
    /// Last validation loss.
    pub final_val_loss: Option<f64>,
    /// `(step, π(k))` snapshots over training (at most ~200).
    pub pi_history: Vec<(usize, Vec<f32>)>,
    /// Mean unweighted loss per timestep bucket: `(first k, last k, mean loss)`,
    /// from the final validation pass (training losses of the second half when
    /// there is no validation set).
    pub loss_per_bucket: Vec<(usize, usize, f64)>,
    /// Episode sampler weights at the end, one per training episode.
    pub trajectory_weights: Vec<f32>,
    /// Dataset episode index of each training episode (same order as the weights).
    pub train_episodes: Vec<usize>,
    /// Held-out episodes.
    pub val_episodes: Vec<usize>,
    /// Mean step wall time, milliseconds.
    pub mean_step_ms: f64,
    /// The last checkpoint written.
    pub last_checkpoint: Option<PathBuf>,
}

/// Timestep buckets of [`TrainSummary::loss_per_bucket`].
const BUCKETS: usize = 10;

/// Mean unweighted loss per band of timesteps.
pub(crate) struct LossBuckets {
    k: usize,
    sum: [f64; BUCKETS],
    n: [usize; BUCKETS],
}

impl LossBuckets {
    /// Empty buckets over `k` training timesteps.
    pub(crate) fn new(k: usize) -> Self {
        LossBuckets {
            k: k.max(1),
            sum: [0.0; BUCKETS],
            n: [0; BUCKETS],
        }
    }

    /// Adds the losses of samples drawn at timesteps `ts`.
    pub(crate) fn add(&mut self, ts: &[i64], losses: &[f32]) {
        for (&t, &l) in ts.iter().zip(losses) {
            let i = ((t.max(0) as usize) * BUCKETS / self.k).min(BUCKETS - 1);
            self.sum[i] += l as f64;
            self.n[i] += 1;
        }
    }

    /// `(first k, last k, mean loss)` of every non-empty bucket.
    pub(crate) fn rows(&self) -> Vec<(usize, usize, f64)> {
        let k = self.k;
        (0..BUCKETS)
            .filter(|&i| self.n[i] > 0)
            .map(|i| {
                let lo = (i * k).div_ceil(BUCKETS);
                let hi = ((i + 1) * k).div_ceil(BUCKETS).saturating_sub(1);
                (lo, hi, self.sum[i] / self.n[i] as f64)
            })
            .collect()
    }
}

/// Entropy of a distribution in nats (`ln K` when uniform over K).
pub(crate) fn entropy(p: &[f32]) -> f64 {
    -p.iter()
        .filter(|&&x| x > 0.0)
        .map(|&x| x as f64 * (x as f64).ln())
        .sum::<f64>()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_cover_k_and_average() {
        let mut b = LossBuckets::new(100);
        b.add(&[0, 9, 10, 99], &[1.0, 3.0, 5.0, 7.0]);
        assert_eq!(b.rows(), vec![(0, 9, 2.0), (10, 19, 5.0), (90, 99, 7.0)]);
    }

    #[test]
    fn entropy_of_uniform_is_ln_k() {
        assert!((entropy(&[0.25; 4]) - 4f64.ln()).abs() < 1e-9);
        assert_eq!(entropy(&[1.0, 0.0]), 0.0);
    }
}
