//! Running mean and variance per slot (a timestep or a band of timesteps),
//! shared by the `per_timestep` rewards of `aln` and `aln-reweight` and
//! `kim`'s loss-decrease estimate.
use tch::Tensor;

use crate::AlnError;

/// Observations of a slot before `per_timestep` rewards standardise against
/// it (σ_k from fewer is unreliable).
pub(crate) const PER_TIMESTEP_MIN_COUNT: f64 = 8.0;

/// Exponentially weighted mean and variance per slot. The n-th observation
/// of a slot has weight a = 1 − min(β, 1 − 1/n): the first 1/(1 − β)
/// observations give the exact running (population) mean and variance, later
/// ones an EMA with momentum β (West's weighted update, so no sum of squares
/// cancels).
#[derive(Debug, Clone)]
pub(crate) struct RunningStats {
    momentum: f64,
    count: Vec<f64>,
    mean: Vec<f64>,
    var: Vec<f64>,
}

impl RunningStats {
    pub(crate) fn new(slots: usize, momentum: f64) -> Self {
        RunningStats {
            momentum,
            count: vec![0.0; slots],
            mean: vec![0.0; slots],
            var: vec![0.0; slots],
        }
    }

    pub(crate) fn observe(&mut self, slot: usize, x: f64) {
        self.count[slot] += 1.0;
        let a = 1.0 - self.momentum.min(1.0 - 1.0 / self.count[slot]);
        let d = x - self.mean[slot];
        self.mean[slot] += a * d;
        self.var[slot] = (1.0 - a) * (self.var[slot] + a * d * d);
    }

    /// The running mean of `slot` (0 before its first observation).
    pub(crate) fn mean(&self, slot: usize) -> f64 {
        self.mean[slot]
    }

    /// (x − mean)/(sd + 1e-8) of each `(slot, x)` against the statistics
    /// before this call, 0 for a slot seen fewer than `min_count` times; then
    /// every x is observed. The scores of one batch so never include itself.
    pub(crate) fn standardise_then_observe(
        &mut self,
        samples: &[(usize, f64)],
        min_count: f64,
    ) -> Vec<f64> {
        let z = samples
            .iter()
            .map(|&(s, x)| {
                if self.count[s] < min_count {
                    0.0
                } else {
                    (x - self.mean[s]) / (self.var[s].sqrt() + 1e-8)
                }
            })
            .collect();
        for &(s, x) in samples {
            self.observe(s, x);
        }
        z
    }

    /// The statistics as f64 tensors `{prefix}.count|mean|var`, for exact restores.
    pub(crate) fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        [
            ("count", &self.count),
            ("mean", &self.mean),
            ("var", &self.var),
        ]
        .into_iter()
        .map(|(n, v)| (format!("{prefix}.{n}"), Tensor::from_slice(v)))
        .collect()
    }

    /// Restores [`RunningStats::state_tensors`]' output; nothing changes on error.
    pub(crate) fn load(
        &mut self,
        prefix: &str,
        tensors: &[(String, Tensor)],
    ) -> Result<(), AlnError> {
        let n = self.count.len();
        let mut vals = Vec::with_capacity(3);
        for name in ["count", "mean", "var"] {
            let full = format!("{prefix}.{name}");
            let t = tensors
                .iter()
                .find(|(k, _)| *k == full)
                .map(|(_, t)| t)
                .ok_or_else(|| AlnError::State(format!("tensor `{full}` is missing")))?;
            let v = Vec::<f64>::try_from(&t.to_kind(tch::Kind::Double).view([-1]))?;
            if v.len() != n || v.iter().any(|x| !x.is_finite()) {
                return Err(AlnError::State(format!(
                    "`{full}`: expected {n} finite values, found {} values",
                    v.len()
                )));
            }
            vals.push(v);
        }
        self.var = vals.pop().unwrap_or_default();
        self.mean = vals.pop().unwrap_or_default();
        self.count = vals.pop().unwrap_or_default();
        Ok(())
    }
}

/// Why `m` cannot be the momentum of running statistics, if it cannot (it must lie in (0, 1)).
pub(crate) fn momentum_error(m: f64) -> Option<String> {
    (!(m > 0.0 && m < 1.0)).then(|| format!("{m} is out of range; valid: (0, 1)"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_observations_give_the_exact_mean_and_variance_then_an_ema() {
        let mut s = RunningStats::new(2, 0.75);
        for x in [1.0, 2.0, 6.0] {
            s.observe(1, x);
        }
        // n = 3 ≤ 1/(1 − β) = 4: the population mean 3 and variance 14/3
        assert!((s.mean(1) - 3.0).abs() < 1e-12 && (s.var[1] - 14.0 / 3.0).abs() < 1e-12);
        assert_eq!((s.count[0], s.mean(0)), (0.0, 0.0));
        s.observe(1, 3.0); // n = 4: still exact
        s.observe(1, 7.0); // n = 5: weight 1 − β = 0.25
        assert!((s.mean(1) - 4.0).abs() < 1e-12, "{}", s.mean(1));
        let z = s.standardise_then_observe(&[(1, 4.0 + 2.0 * s.var[1].sqrt()), (0, 9.0)], 2.0);
        assert!((z[0] - 2.0).abs() < 1e-6 && z[1] == 0.0, "{z:?}");
        assert_eq!(s.count[0], 1.0);
        let mut t = RunningStats::new(2, 0.75);
        t.load("x", &s.state_tensors("x")).unwrap();
        assert_eq!((&t.count, &t.mean, &t.var), (&s.count, &s.mean, &s.var));
        assert!(RunningStats::new(3, 0.75)
            .load("x", &s.state_tensors("x"))
            .unwrap_err()
            .to_string()
            .contains("expected 3"));
    }
}
