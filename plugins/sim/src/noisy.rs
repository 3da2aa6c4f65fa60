//! Deliberately noisy demonstrations: the scripted expert with its commanded
//! position perturbed by smooth random drift that grows with the commanded
//! speed (a hand that shakes more the faster it moves), so the data holds
//! known suboptimal episodes (wandering, longer paths) beside the clean ones,
//! while the slow, precise moves (grasp, place) stay precise enough to
//! succeed. What training-time re-weighting is measured on.
use rand_distr::{Distribution, Normal};
use vadf_api::rng::{seeded, Rng};

use crate::world::Expert;

/// How much a noisy demo's drift moves each step's commanded position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drift {
    /// Standard deviation of the offset added to the commanded x and y
    /// (workspace units; the workspace is the unit square).
    pub std: f32,
    /// Correlation of the offset from one step to the next (AR(1)): 0 is
    /// white jitter, close to 1 a slow wander that the expert's feedback
    /// keeps correcting.
    pub correlation: f32,
}

impl Default for Drift {
    /// 0.015 with correlation 0.8: demos 1.3× longer than clean ones of the
    /// same seeds (both tasks, seeds 60..), none lost on pick-place, 6 in 26
    /// on push (a failed demo is skipped; see `Demos::skipped`).
    fn default() -> Self {
        Drift {
            std: 0.015,
            correlation: 0.8,
        }
    }
}

/// The experts' fast step (their `fast` lead before the per-episode speed
/// factor): at this commanded step or more the drift has its full size.
const FULL_DRIFT_STEP: f32 = 0.02;

/// The expert with an AR(1) offset on its commanded position (the first two
/// action values of both tasks, targets for the first two state values), scaled
/// by the commanded step over [`FULL_DRIFT_STEP`] (at most 1); the other values
/// (the gripper) are untouched.
pub struct NoisyExpert {
    inner: Box<dyn Expert>,
    rng: Rng,
    innovation: Normal<f32>,
    correlation: f32,
    offset: [f32; 2],
}

impl NoisyExpert {
    /// Wraps `inner`; `seed` draws the drift (its own stream, so the noise
    /// never shifts the expert's own choices).
    pub fn new(inner: Box<dyn Expert>, drift: Drift, seed: u64) -> Self {
        let rho = drift.correlation.clamp(0.0, 0.999);
        // The stationary std of the AR(1) is `drift.std`.
        let innovation = Normal::new(0.0, drift.std * (1.0 - rho * rho).sqrt())
            .unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("zero std is valid"));
        NoisyExpert {
            inner,
            rng: seeded(seed),
            innovation,
            correlation: rho,
            offset: [0.0; 2],
        }
    }
}

impl Expert for NoisyExpert {
    fn act(&mut self, state: &[f32]) -> Vec<f32> {
        let mut a = self.inner.act(state);
        let step = match state {
            [x, y, ..] => (a[0] - x).hypot(a[1] - y),
            _ => FULL_DRIFT_STEP,
        };
        let scale = (step / FULL_DRIFT_STEP).min(1.0);
        for (o, v) in self.offset.iter_mut().zip(a.iter_mut()) {
            *o = self.correlation * *o + self.innovation.sample(&mut self.rng);
            // Commanded positions live in the unit square for both tasks.
            *v = (*v + scale * *o).clamp(0.0, 1.0);
        }
        a
    }

    fn demonstrates_recovery(&self) -> bool {
        self.inner.demonstrates_recovery()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Still;
    impl Expert for Still {
        fn act(&mut self, _: &[f32]) -> Vec<f32> {
            vec![0.5, 0.5, 1.0]
        }
    }

    #[test]
    fn drift_has_the_asked_std_and_correlation_and_spares_the_gripper() {
        let drift = Drift {
            std: 0.02,
            correlation: 0.8,
        };
        let mut e = NoisyExpert::new(Box::new(Still), drift, 7);
        let xs: Vec<f32> = (0..20_000)
            .map(|_| {
                let a = e.act(&[]);
                assert_eq!(a[2], 1.0, "the gripper value is not perturbed");
                a[0] - 0.5
            })
            .collect();
        let n = xs.len() as f32;
        let mean = xs.iter().sum::<f32>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n;
        let lag1 = xs
            .windows(2)
            .map(|w| (w[0] - mean) * (w[1] - mean))
            .sum::<f32>()
            / (n - 1.0);
        assert!((var.sqrt() - 0.02).abs() < 0.002, "std {}", var.sqrt());
        assert!(
            (lag1 / var - 0.8).abs() < 0.03,
            "correlation {}",
            lag1 / var
        );
    }

    #[test]
    fn zero_std_is_the_expert_itself() {
        let drift = Drift {
            std: 0.0,
            correlation: 0.5,
        };
        let mut e = NoisyExpert::new(Box::new(Still), drift, 1);
        assert_eq!(e.act(&[]), vec![0.5, 0.5, 1.0]);
    }
}
