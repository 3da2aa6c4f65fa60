//! A stage's prototype: its feature statistics and difficulty measures, and
//! the likelihood of a feature row under it.
use serde::{Deserialize, Serialize};

use super::layout::Layout;

/// A stage's recognisable signature: the feature layout and per-feature
/// mean/std in raw units, plus difficulty measures. Kept in the stage
/// template's `signature` (see [`Prototype::to_signature`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Prototype {
    /// The feature layout.
    pub layout: Layout,
    /// Per-column weight.
    pub weights: Vec<f32>,
    /// Per-column mean.
    pub mean: Vec<f32>,
    /// Per-column standard deviation (floored).
    pub std: Vec<f32>,
    /// Mean speed in the stage.
    pub mean_speed: f32,
    /// Gripper events (open/close) per demo in the stage.
    pub gripper_events: f32,
    /// Mean fraction of a demo the stage lasts.
    pub frac: f32,
}

impl Prototype {
    /// Log-likelihood of a feature row (weighted diagonal Gaussian).
    pub fn log_likelihood(&self, x: &[f32]) -> f32 {
        self.log_likelihood_where(x, |_| true)
    }

    /// [`Prototype::log_likelihood`] over the columns `use_col` accepts.
    pub(super) fn log_likelihood_where(&self, x: &[f32], use_col: impl Fn(usize) -> bool) -> f32 {
        let mut ll = 0.0;
        for j in (0..self.mean.len().min(x.len())).filter(|&j| use_col(j)) {
            let z = (x[j] - self.mean[j]) / self.std[j];
            ll -= 0.5 * self.weights[j] * (z * z) + self.weights[j] * self.std[j].ln();
        }
        ll
    }
}
