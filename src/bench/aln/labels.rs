//! Where re-weighting puts the episodes the data set knows to be different:
//! per run with a re-weighting episode sampler, the end-of-training weights
//! of each labelled group (`noisy`, `recovery`, ...) against the `clean`
//! episodes of the same run, with a Welch 95 % interval of the difference.
//! The paper's intent is "hard ⇒ higher": the noisy demos are the hard ones.
use serde::{Deserialize, Serialize};
use vadf_runtime::trainer::LabelWeights;

use super::summary::t95;
use crate::bench::stats::MeanStd;

/// The label every other group is compared with.
pub const REFERENCE_LABEL: &str = "clean";

/// Which way a group's weights lie from the clean episodes'.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// The whole interval of (group − clean) is above 0.
    Higher,
    /// The whole interval is below 0.
    Lower,
    /// The interval holds 0.
    NoDifference,
    /// Fewer than two episodes on a side: no test.
    Undetermined,
}

impl std::fmt::Display for Direction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Direction::Higher => "higher",
            Direction::Lower => "LOWER",
            Direction::NoDifference => "no sig. difference",
            Direction::Undetermined => "no test (< 2 episodes)",
        })
    }
}

/// One labelled group of one run against that run's clean episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelComparison {
    /// The group's label.
    pub label: String,
    /// Its episodes.
    pub episodes: usize,
    /// Its mean weight.
    pub mean: f64,
    /// Clean episodes of the run.
    pub clean_episodes: usize,
    /// Their mean weight.
    pub clean_mean: f64,
    /// `mean / clean_mean`.
    pub ratio: f64,
    /// Welch 95 % interval of `mean − clean_mean`.
    pub diff_ci: [f64; 2],
    /// From `diff_ci`.
    pub direction: Direction,
}

/// Every non-clean group of a run against its clean group (empty when the
/// run has no clean episodes or no other label).
pub fn compare(groups: &[LabelWeights]) -> Vec<LabelComparison> {
    let values = |g: &LabelWeights| g.weights.iter().map(|&w| w as f64).collect::<Vec<_>>();
    let Some(clean) = groups.iter().find(|g| g.label == REFERENCE_LABEL) else {
        return Vec::new();
    };
    let c = values(clean);
    groups
        .iter()
        .filter(|g| g.label != REFERENCE_LABEL)
        .map(|g| {
            let x = values(g);
            let (diff_ci, direction) = welch(&x, &c);
            let (m, cm) = (MeanStd::of(&x).mean, MeanStd::of(&c).mean);
            LabelComparison {
                label: g.label.clone(),
                episodes: x.len(),
                mean: m,
                clean_episodes: c.len(),
                clean_mean: cm,
                ratio: m / cm,
                diff_ci,
                direction,
            }
        })
        .collect()
}

/// Welch's 95 % interval of `mean(x) − mean(y)` and its direction.
fn welch(x: &[f64], y: &[f64]) -> ([f64; 2], Direction) {
    let (nx, ny) = (x.len() as f64, y.len() as f64);
    if x.len() < 2 || y.len() < 2 {
        return ([f64::NAN; 2], Direction::Undetermined);
    }
    let (a, b) = (MeanStd::of(x), MeanStd::of(y));
    let (vx, vy) = (a.std.powi(2) / nx, b.std.powi(2) / ny);
    let se = (vx + vy).sqrt();
    let df = if se > 0.0 {
        (vx + vy).powi(2) / (vx.powi(2) / (nx - 1.0) + vy.powi(2) / (ny - 1.0))
    } else {
        nx + ny - 2.0
    };
    let half = t95(df.floor().max(1.0) as usize) * se;
    let d = a.mean - b.mean;
    let ci = [d - half, d + half];
    let dir = if ci[0] > 0.0 {
        Direction::Higher
    } else if ci[1] < 0.0 {
        Direction::Lower
    } else {
        Direction::NoDifference
    };
    (ci, dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn group(label: &str, w: &[f32]) -> LabelWeights {
        LabelWeights {
            label: label.into(),
            weights: w.to_vec(),
        }
    }

    #[test]
    fn noisy_weights_above_clean_are_higher_and_below_are_lower() {
        let clean = group("clean", &[1.0, 0.98, 1.02, 0.99, 1.01]);
        let up = compare(&[clean.clone(), group("noisy", &[1.2, 1.25, 1.18, 1.22])]);
        assert_eq!(up.len(), 1);
        assert_eq!(up[0].direction, Direction::Higher);
        assert!((up[0].ratio - 1.2125).abs() < 1e-3, "{}", up[0].ratio);
        // A sampler that pushes the hard episodes down must fail the paper's direction.
        let down = compare(&[group("noisy", &[0.8, 0.82, 0.79]), clean.clone()]);
        assert_eq!(down[0].direction, Direction::Lower);
        let same = compare(&[clean.clone(), group("noisy", &[0.97, 1.03, 1.0])]);
        assert_eq!(same[0].direction, Direction::NoDifference);
        assert_eq!(
            compare(&[clean, group("noisy", &[1.5])])[0].direction,
            Direction::Undetermined
        );
        assert!(
            compare(&[group("noisy", &[1.0, 2.0])]).is_empty(),
            "no clean group"
        );
    }
}
