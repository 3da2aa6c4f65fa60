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
    /// The dataset's label of each training episode (same order; empty when
    /// the data has none, see `EpisodeBuffer::episode_labels`).
    #[serde(default)]
    pub trajectory_labels: Vec<String>,
    /// Held-out episodes.
    pub val_episodes: Vec<usize>,
    /// Ranks that trained together (1: one process).
    #[serde(default = "one")]
    pub world_size: usize,
    /// Mean step wall time, milliseconds.
    pub mean_step_ms: f64,
    /// The last checkpoint written.
    pub last_checkpoint: Option<PathBuf>,
}

fn one() -> usize {
    1
}

/// The end-of-training weights of the training episodes sharing a label.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelWeights {
    /// The dataset's label (`"clean"`, `"noisy"`, ...).
    pub label: String,
    /// Each episode's weight, in training-episode order.
    pub weights: Vec<f32>,
}

impl LabelWeights {
    /// Mean weight.
    pub fn mean(&self) -> f64 {
        self.weights.iter().map(|&w| w as f64).sum::<f64>() / self.weights.len().max(1) as f64
    }
}

impl TrainSummary {
    /// The trajectory weights grouped by label, labels in order of first
    /// appearance (empty without labels or weights).
    pub fn weights_by_label(&self) -> Vec<LabelWeights> {
        group_by_label(&self.trajectory_labels, &self.trajectory_weights)
    }
}

/// `weights` grouped by `labels` (empty unless they pair up one to one).
fn group_by_label(labels: &[String], weights: &[f32]) -> Vec<LabelWeights> {
    let mut out: Vec<LabelWeights> = Vec::new();
    if labels.len() != weights.len() {
        return out;
    }
    for (l, &w) in labels.iter().zip(weights) {
        match out.iter_mut().find(|g| &g.label == l) {
            Some(g) => g.weights.push(w),
            None => out.push(LabelWeights {
                label: l.clone(),
                weights: vec![w],
            }),
        }
    }
    out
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
    fn weights_group_by_label_in_order_of_appearance() {
        let labels: Vec<String> = ["noisy", "clean", "noisy"].map(String::from).to_vec();
        let g = group_by_label(&labels, &[2.0, 1.0, 4.0]);
        assert_eq!(g.len(), 2);
        assert_eq!((g[0].label.as_str(), g[0].mean()), ("noisy", 3.0));
        assert_eq!(
            (g[1].label.as_str(), g[1].weights.clone()),
            ("clean", vec![1.0])
        );
        assert!(
            group_by_label(&labels, &[1.0]).is_empty(),
            "unpaired: no groups"
        );
    }

    #[test]
    fn entropy_of_uniform_is_ln_k() {
        assert!((entropy(&[0.25; 4]) - 4f64.ln()).abs() < 1e-9);
        assert_eq!(entropy(&[1.0, 0.0]), 0.0);
    }
}
