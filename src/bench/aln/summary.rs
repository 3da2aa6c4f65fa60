//! The numbers and verdicts of `vadf bench aln`, from the runs alone: per
//! arm and schedule the success-vs-steps curve (mean ± std over seeds),
//! steps to the target success, and the paired comparison with `uniform`
//! (same training seed, same reset seeds) with its verdict; the validation
//! loss curve; the per-step overhead against uniform's step.
//!
//! The verdict is a paired t-test over training seeds of the difference in
//! success averaged over the checkpoints: `better` / `worse` when the 95 %
//! interval excludes 0. With 3 seeds the test has 2 degrees of freedom
//! (t = 4.30): only a large, consistent difference is significant, and a
//! real one of a few points is usually not. The percentile bootstrap over
//! seeds is shown beside it, but with 3 seeds it has 10 distinct resamples
//! and is far too narrow to decide on.
use serde::{Deserialize, Serialize};
use vadf_runtime::eval::interval::{difference, paired_bootstrap, BOOTSTRAP_RESAMPLES};

use super::arms::BASELINE;
use super::run::RunResult;
use crate::bench::stats::MeanStd;

/// The per-step overhead each arm is held to against uniform's step (issue 16).
pub const OVERHEAD_TARGET: f64 = 0.02;

/// Two-sided 95 % quantile of Student's t with `df` degrees of freedom
/// (normal beyond 30).
pub fn t95(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        _ => 1.96,
    }
}

/// How an arm compares with uniform.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Significantly more successful.
    Better,
    /// Significantly less successful.
    Worse,
    /// The 95 % interval holds 0.
    NoDifference,
    /// Fewer than two seed pairs: no test.
    Undetermined,
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Verdict::Better => "better",
            Verdict::Worse => "WORSE",
            Verdict::NoDifference => "no sig. difference",
            Verdict::Undetermined => "no test (1 seed)",
        })
    }
}

/// A paired comparison with uniform over training seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    /// Per seed: arm − uniform, success averaged over the checkpoints.
    pub diffs: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// Paired t 95 % interval of the mean (NaN with one pair).
    pub t_ci: [f64; 2],
    /// Percentile bootstrap 95 % interval over seeds (for reference only).
    pub bootstrap_ci: [f64; 2],
    /// Newcombe 95 % interval of the final checkpoint's pooled success
    /// difference (episodes of all seeds pooled; ignores seed variation).
    pub final_pooled_ci: [f64; 2],
    /// From `t_ci`.
    pub verdict: Verdict,
}

/// The paired test of per-seed differences (`finals`: pooled final
/// successes and episodes of the arm, then of uniform).
pub fn paired(diffs: Vec<f64>, finals: [(usize, usize); 2]) -> Paired {
    let n = diffs.len();
    let s = MeanStd::of(&diffs);
    let half = t95(n.saturating_sub(1)) * s.std / (n as f64).sqrt();
    let t_ci = [s.mean - half, s.mean + half];
    let verdict = if n < 2 {
        Verdict::Undetermined
    } else if t_ci[0] > 0.0 {
        Verdict::Better
    } else if t_ci[1] < 0.0 {
        Verdict::Worse
    } else {
        Verdict::NoDifference
    };
    let bootstrap_ci = paired_bootstrap(n, BOOTSTRAP_RESAMPLES, 0, |idx| {
        idx.iter().map(|&i| diffs[i]).sum::<f64>() / idx.len() as f64
    });
    let [(sa, na), (su, nu)] = finals;
    Paired {
        mean: s.mean,
        t_ci,
        bootstrap_ci,
        final_pooled_ci: difference(sa, na, su, nu),
        verdict,
        diffs,
    }
}

/// `(step, mean ± std over runs)` of `f(run)`, at the steps every run has.
pub fn mean_curve(
    runs: &[RunResult],
    f: impl Fn(&RunResult) -> Vec<(usize, f64)>,
) -> Vec<(usize, MeanStd)> {
    let curves: Vec<Vec<(usize, f64)>> = runs.iter().map(f).collect();
    let Some(first) = curves.first() else {
        return Vec::new();
    };
    first
        .iter()
        .filter_map(|&(step, _)| {
            let v: Vec<f64> = curves
                .iter()
                .filter_map(|c| c.iter().find(|p| p.0 == step).map(|p| p.1))
                .collect();
            (v.len() == curves.len())
                .then(|| MeanStd::nonempty(&v))
                .flatten()
                .map(|s| (step, s))
        })
        .collect()
}

/// The first step whose success rate is at or above `target`.
pub fn steps_to_target(curve: &[(usize, f64)], target: f64) -> Option<usize> {
    curve.iter().find(|(_, r)| *r >= target).map(|&(s, _)| s)
}

/// One arm under one schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScheduleSummary {
    /// The `[eval]` variant's label.
    pub schedule: String,
    /// Success rate per checkpoint, mean ± std over seeds.
    pub curve: Vec<(usize, MeanStd)>,
    /// Success at the last checkpoint over seeds.
    pub final_success: Option<MeanStd>,
    /// Steps to the target over the seeds that reached it.
    pub steps_to_target: Option<MeanStd>,
    /// Seeds that reached the target.
    pub reached: usize,
    /// Against uniform (`None` for uniform itself).
    pub vs_uniform: Option<Paired>,
}

/// The per-step overhead against uniform, per seed pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Overhead {
    /// (sampler time − uniform's sampler time) / uniform's median step.
    pub direct: Option<MeanStd>,
    /// Median step / uniform's median step − 1.
    pub end_to_end: Option<MeanStd>,
    /// Whether the direct estimate's mean is at most [`OVERHEAD_TARGET`].
    pub meets: Option<bool>,
}

/// One arm over all seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmSummary {
    /// Arm name.
    pub name: String,
    /// Its `(timestep, episode)` sampler kinds.
    pub samplers: (String, String),
    /// The arm whose runs these are, when it trains identically (`aln-best` = `aln-mean`).
    pub same_as: Option<String>,
    /// One per seed, in seed order.
    pub runs: Vec<RunResult>,
    /// One per `[eval]` variant.
    pub schedules: Vec<ScheduleSummary>,
    /// Validation loss per validation step, mean ± std over seeds.
    pub val_curve: Vec<(usize, MeanStd)>,
    /// Final validation loss over seeds.
    pub final_val: Option<MeanStd>,
    /// Per seed: final val loss − uniform's.
    pub val_diff: Option<MeanStd>,
    /// Median step time over seeds, ms.
    pub step_ms: Option<MeanStd>,
    /// Mean sampler time per step over seeds, ms.
    pub sampler_ms: Option<MeanStd>,
    /// Against uniform (`None` for uniform itself).
    pub overhead: Option<Overhead>,
}

/// The runs of one arm, as [`summarise`] takes them.
pub struct ArmRuns {
    /// Arm name.
    pub name: String,
    /// Sampler kinds.
    pub samplers: (String, String),
    /// See [`ArmSummary::same_as`].
    pub same_as: Option<String>,
    /// One per seed.
    pub runs: Vec<RunResult>,
}

/// `(arm run, uniform run)` of the same seed.
fn pairs<'a>(arm: &'a [RunResult], uni: &'a [RunResult]) -> Vec<(&'a RunResult, &'a RunResult)> {
    arm.iter()
        .filter_map(|a| uni.iter().find(|u| u.seed == a.seed).map(|u| (a, u)))
        .collect()
}

/// Mean ± std over the pairs where `f` is finite.
fn paired_stat(
    p: &[(&RunResult, &RunResult)],
    f: impl Fn(&RunResult, &RunResult) -> f64,
) -> Option<MeanStd> {
    MeanStd::nonempty(
        &p.iter()
            .map(|(a, u)| f(a, u))
            .filter(|x| x.is_finite())
            .collect::<Vec<_>>(),
    )
}

/// Mean of a curve's rates (NaN when empty).
fn curve_mean(c: &[(usize, f64)]) -> f64 {
    c.iter().map(|p| p.1).sum::<f64>() / c.len() as f64
}

/// Pooled `(successes, episodes)` of the runs' last checkpoint under `schedule`.
fn pooled_final(runs: &[&RunResult], schedule: &str) -> (usize, usize) {
    runs.iter()
        .filter_map(|r| r.success.iter().rev().find(|s| s.schedule == schedule))
        .fold((0, 0), |(s, n), x| (s + x.successes, n + x.episodes))
}

/// One schedule of an arm (`uni`: uniform's runs, `None` for uniform itself).
fn schedule_summary(
    schedule: &str,
    runs: &[RunResult],
    uni: Option<&[RunResult]>,
    target: f64,
) -> ScheduleSummary {
    let reached: Vec<f64> = runs
        .iter()
        .filter_map(|r| steps_to_target(&r.curve(schedule), target).map(|s| s as f64))
        .collect();
    let finals: Vec<f64> = runs
        .iter()
        .filter_map(|r| r.curve(schedule).last().map(|p| p.1))
        .collect();
    let vs_uniform = uni.map(|u| {
        let p = pairs(runs, u);
        let diffs = p
            .iter()
            .map(|(a, u)| curve_mean(&a.curve(schedule)) - curve_mean(&u.curve(schedule)))
            .filter(|d| d.is_finite())
            .collect();
        let (a, u): (Vec<&RunResult>, Vec<&RunResult>) = p.iter().copied().unzip();
        paired(
            diffs,
            [pooled_final(&a, schedule), pooled_final(&u, schedule)],
        )
    });
    ScheduleSummary {
        schedule: schedule.to_string(),
        curve: mean_curve(runs, |r| r.curve(schedule)),
        final_success: MeanStd::nonempty(&finals),
        steps_to_target: MeanStd::nonempty(&reached),
        reached: reached.len(),
        vs_uniform,
    }
}

/// Every arm's summary; uniform's runs (the arm named [`BASELINE`]) are the
/// reference of the others. `schedules`: the `[eval]` labels in order.
pub fn summarise(arms: Vec<ArmRuns>, schedules: &[String], target: f64) -> Vec<ArmSummary> {
    let uni: Vec<RunResult> = arms
        .iter()
        .find(|a| a.name == BASELINE)
        .map(|a| a.runs.clone())
        .unwrap_or_default();
    arms.into_iter()
        .map(|a| {
            let other = (a.name != BASELINE).then_some(uni.as_slice());
            let p = pairs(&a.runs, &uni);
            let of = |f: fn(&RunResult) -> f64| {
                MeanStd::nonempty(
                    &a.runs
                        .iter()
                        .map(f)
                        .filter(|x| x.is_finite())
                        .collect::<Vec<_>>(),
                )
            };
            let overhead = other.map(|_| {
                let direct = paired_stat(&p, |a, u| {
                    (a.mean_sampler_ms - u.mean_sampler_ms) / u.median_step_ms
                });
                Overhead {
                    meets: direct.map(|d| d.mean <= OVERHEAD_TARGET),
                    direct,
                    end_to_end: paired_stat(&p, |a, u| a.median_step_ms / u.median_step_ms - 1.0),
                }
            });
            ArmSummary {
                schedules: schedules
                    .iter()
                    .map(|s| schedule_summary(s, &a.runs, other, target))
                    .collect(),
                val_curve: mean_curve(&a.runs, |r| r.val_losses.clone()),
                final_val: of(|r| r.final_val_loss),
                val_diff: other
                    .and_then(|_| paired_stat(&p, |a, u| a.final_val_loss - u.final_val_loss)),
                step_ms: of(|r| r.median_step_ms),
                sampler_ms: of(|r| r.mean_sampler_ms),
                overhead,
                name: a.name,
                samplers: a.samplers,
                same_as: a.same_as,
                runs: a.runs,
            }
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::bench::aln::run::Success;

    /// A run with success `rates` at steps 10, 20, … under schedule `s`.
    pub(crate) fn run(seed: u64, rates: &[f64], step_ms: f64, sampler_ms: f64) -> RunResult {
        RunResult {
            seed,
            order: 0,
            val_losses: vec![(10, 1.0), (20, 0.5)],
            final_val_loss: 0.5,
            success: rates
                .iter()
                .enumerate()
                .map(|(i, r)| Success {
                    step: 10 * (i + 1),
                    schedule: "s".into(),
                    successes: (r * 10.0).round() as usize,
                    episodes: 10,
                })
                .collect(),
            timed_steps: 2,
            median_step_ms: step_ms,
            mean_sampler_ms: sampler_ms,
            final_sampler_entropy: 0.0,
            final_pi_peak: 1.0,
            trajectory_weight_range: None,
            label_weights: Vec::new(),
            val_episodes: vec![0],
            train_s: 0.0,
            eval_s: 0.0,
            dir: Default::default(),
        }
    }

    pub(crate) fn arm(name: &str, runs: Vec<RunResult>) -> ArmRuns {
        ArmRuns {
            name: name.into(),
            samplers: ("x".into(), "y".into()),
            same_as: None,
            runs,
        }
    }

    fn uniform() -> ArmRuns {
        arm(
            "uniform",
            vec![
                run(0, &[0.2, 0.6, 0.8], 100.0, 0.0),
                run(1, &[0.3, 0.7, 0.9], 100.0, 0.0),
                run(2, &[0.1, 0.5, 0.8], 100.0, 0.0),
            ],
        )
    }

    fn summary_of(other: ArmRuns) -> ArmSummary {
        summarise(vec![uniform(), other], &["s".into()], 0.8).remove(1)
    }

    #[test]
    fn an_arm_worse_than_uniform_is_reported_worse() {
        let worse = summary_of(arm(
            "kim",
            vec![
                run(0, &[0.0, 0.2, 0.4], 100.0, 1.0),
                run(1, &[0.1, 0.3, 0.5], 100.0, 1.0),
                run(2, &[0.0, 0.1, 0.4], 100.0, 1.0),
            ],
        ));
        let s = &worse.schedules[0];
        let p = s.vs_uniform.as_ref().unwrap();
        assert_eq!(p.verdict, Verdict::Worse, "{p:?}");
        assert!(p.mean < -0.3 && p.t_ci[1] < 0.0);
        assert!(p.final_pooled_ci[1] < 0.0, "pooled finals 13/30 vs 25/30");
        assert_eq!((s.reached, s.steps_to_target), (0, None));
        assert_eq!(format!("{}", p.verdict), "WORSE");
    }

    #[test]
    fn better_same_and_single_seed_arms() {
        let better = summary_of(arm(
            "aln-mean",
            vec![
                run(0, &[0.6, 0.9, 1.0], 100.0, 1.0),
                run(1, &[0.7, 1.0, 1.0], 100.0, 1.0),
                run(2, &[0.5, 0.8, 1.0], 100.0, 1.0),
            ],
        ));
        let s = &better.schedules[0];
        assert_eq!(s.vs_uniform.as_ref().unwrap().verdict, Verdict::Better);
        assert_eq!(s.reached, 3);
        assert_eq!(s.steps_to_target.unwrap().mean, 20.0);
        // the same runs as uniform: no difference
        let same = summary_of(ArmRuns {
            name: "aln-best".into(),
            ..uniform()
        });
        let p = same.schedules[0].vs_uniform.as_ref().unwrap();
        assert_eq!(p.verdict, Verdict::NoDifference);
        assert_eq!(p.diffs, [0.0; 3]);
        // noisy, opposite signs: no difference
        let noisy = summary_of(arm(
            "min-snr",
            vec![
                run(0, &[0.5, 0.8, 0.9], 100.0, 0.0),
                run(1, &[0.1, 0.4, 0.6], 100.0, 0.0),
                run(2, &[0.2, 0.6, 0.8], 100.0, 0.0),
            ],
        ));
        assert_eq!(
            noisy.schedules[0].vs_uniform.as_ref().unwrap().verdict,
            Verdict::NoDifference
        );
        // one seed: no test
        let one = summarise(
            vec![
                arm("uniform", vec![run(0, &[0.5], 100.0, 0.0)]),
                arm("kim", vec![run(0, &[0.0], 100.0, 0.0)]),
            ],
            &["s".into()],
            0.8,
        );
        assert_eq!(
            one[1].schedules[0].vs_uniform.as_ref().unwrap().verdict,
            Verdict::Undetermined
        );
        assert!(
            one[0].schedules[0].vs_uniform.is_none(),
            "uniform is the reference"
        );
    }

    #[test]
    fn overhead_meets_or_misses_the_target() {
        let cheap = summary_of(arm(
            "aln-mean",
            (0..3).map(|s| run(s, &[0.0], 101.0, 1.5)).collect(),
        ));
        let o = cheap.overhead.unwrap();
        assert!((o.direct.unwrap().mean - 0.015).abs() < 1e-12);
        assert!((o.end_to_end.unwrap().mean - 0.01).abs() < 1e-12);
        assert_eq!(o.meets, Some(true));
        let dear = summary_of(arm(
            "aln-mean",
            (0..3).map(|s| run(s, &[0.0], 103.0, 2.5)).collect(),
        ));
        assert_eq!(dear.overhead.unwrap().meets, Some(false));
    }

    #[test]
    fn curves_and_targets() {
        let u = uniform();
        let c = mean_curve(&u.runs, |r| r.curve("s"));
        assert_eq!(c.iter().map(|p| p.0).collect::<Vec<_>>(), [10, 20, 30]);
        assert!((c[0].1.mean - 0.2).abs() < 1e-12 && (c[0].1.std - 0.1).abs() < 1e-12);
        assert_eq!(
            steps_to_target(&[(1, 0.5), (2, 0.8), (3, 0.7)], 0.8),
            Some(2)
        );
        assert_eq!(steps_to_target(&[(1, 0.5)], 0.8), None);
        assert_eq!(t95(2), 4.303);
        assert_eq!(t95(100), 1.96);
        assert!(t95(0).is_nan());
    }
}
