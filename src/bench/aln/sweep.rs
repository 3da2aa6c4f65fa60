//! The λ sweep behind `aln-best`: ALN (reduction `mean`, no re-weighting)
//! trained once per λ on the sweep seed, a training seed none of the
//! compared runs uses; the λ with the lowest final validation loss wins
//! (ties: the larger λ, the one nearer uniform). The winner is then
//! evaluated on the training seeds like every other arm, so its choice is
//! not scored on the runs that made it.
use serde::{Deserialize, Serialize};

/// One λ of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepPoint {
    /// λ (`entropy_coef`).
    pub lambda: f64,
    /// Final validation loss on the sweep seed.
    pub final_val_loss: f64,
    /// Entropy of π(k) at the end, nats.
    pub final_sampler_entropy: f64,
}

/// The sweep's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    /// Training seed of the sweep runs.
    pub seed: u64,
    /// One per λ, in the order swept.
    pub points: Vec<SweepPoint>,
    /// The chosen λ (`None`: no finite loss).
    pub best: Option<f64>,
}

/// The λ with the lowest finite final validation loss (ties: the larger λ).
pub fn best_lambda(points: &[SweepPoint]) -> Option<f64> {
    points
        .iter()
        .filter(|p| p.final_val_loss.is_finite())
        .min_by(|a, b| {
            a.final_val_loss
                .total_cmp(&b.final_val_loss)
                .then(b.lambda.total_cmp(&a.lambda))
        })
        .map(|p| p.lambda)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(lambda: f64, v: f64) -> SweepPoint {
        SweepPoint {
            lambda,
            final_val_loss: v,
            final_sampler_entropy: 0.0,
        }
    }

    #[test]
    fn the_lowest_loss_wins_and_ties_go_to_the_larger_lambda() {
        assert_eq!(
            best_lambda(&[p(0.1, 0.3), p(1.0, 0.2), p(10.0, 0.25)]),
            Some(1.0)
        );
        assert_eq!(best_lambda(&[p(0.1, 0.2), p(10.0, 0.2)]), Some(10.0));
        assert_eq!(best_lambda(&[p(0.1, f64::NAN), p(1.0, 0.9)]), Some(1.0));
        assert_eq!(best_lambda(&[p(0.1, f64::NAN)]), None);
    }
}
