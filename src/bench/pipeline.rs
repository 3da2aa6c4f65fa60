//! `vadf bench pipeline`: pipelined inference (`[eval] pipeline`) against
//! the sequential rollout it replaces, on the same checkpoint, reset seeds
//! and noise, with the robot paced to a control period of wall time
//! ([`Paced`]: each step returns one period after it was called, as a real
//! robot's does), so the time the robot stands still waiting for its next
//! chunk is real time, measured at the robot: the gaps between the end of
//! one step and the call of the next.
//!
//! Per variant of the config, a pipelined rollout is **met** when
//! 1. the robot's wait per hand-over is at most [`WAIT_SHARE`] of the
//!    sequential rollout's (the upper end of the paired bootstrap 95%
//!    interval of the ratio, episodes paired by reset seed);
//! 2. its success is not significantly lower: Newcombe's 95% interval of
//!    (pipelined − sequential) reaches 0 or above;
//! 3. its hand-overs are not rougher than the sequential rollout's: the
//!    mean action jump at a hand-over (the largest change of one action
//!    dimension from the last action of a chunk to the first of the next),
//!    pipelined / sequential, has a paired bootstrap 95% interval reaching 1
//!    or below. (A binary gripper command jumps by its whole range when it
//!    toggles, inside chunks as at hand-overs, so the largest jump says
//!    nothing on such tasks; the mean over hand-overs does.)
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use vadf_api::{Observation, Result, RobotIo, RobotSpec, StepOutcome, VadfError};
use vadf_runtime::eval::interval::{difference, paired_bootstrap, wilson, BOOTSTRAP_RESAMPLES};
use vadf_runtime::eval::MeanStd;
use vadf_runtime::pipeline::PipelineOptions;
use vadf_runtime::rollout::EpisodeRecord;

/// The pipelined robot's wait per hand-over, as a share of the sequential
/// rollout's, at or under which the latency counts as hidden.
pub const WAIT_SHARE: f64 = 0.05;
/// The pipeline the bench runs when neither the command line nor the config's
/// `[eval] pipeline` sets one.
pub const DEFAULT_PIPELINE: PipelineOptions = PipelineOptions {
    lead_steps: 2,
    blend_steps: 2,
};

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// What a [`Paced`] robot saw of one episode.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PacedEpisode {
    /// Reset seed.
    pub seed: u64,
    /// Time the robot stood still, ms: the sum of the gaps between the end
    /// of one step and the call of the next (before the first step, the
    /// robot has not started: not counted).
    pub wait_ms: f64,
    /// From the first step's call to the last step's end, ms.
    pub wall_ms: f64,
    /// Every action, in the order executed.
    pub actions: Vec<Vec<f32>>,
}

/// The episodes the [`Paced`] robots of one run saw (workers share it).
#[derive(Default)]
pub struct PaceLog(Mutex<Vec<PacedEpisode>>);

impl PaceLog {
    fn with<R>(&self, f: impl FnOnce(&mut Vec<PacedEpisode>) -> R) -> R {
        f(&mut self.0.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// The episodes so far, emptying the log.
    pub fn take(&self) -> Vec<PacedEpisode> {
        self.with(std::mem::take)
    }
}

/// A robot whose every step lasts at least `period` of wall time: `act`
/// returns no earlier than `period` after it was called (the simulator's
/// step covers one control period; hardware returns its next observation
/// one period later), and what the robot executed and waited goes to the log.
pub struct Paced {
    inner: Box<dyn RobotIo>,
    period: Duration,
    log: Arc<PaceLog>,
    episode: Option<usize>,
    first_call: Option<Instant>,
    last_end: Option<Instant>,
}

impl Paced {
    /// Paces `inner` to `period` per step, logging into `log`.
    pub fn new(inner: Box<dyn RobotIo>, period: Duration, log: Arc<PaceLog>) -> Self {
        Paced {
            inner,
            period,
            log,
            episode: None,
            first_call: None,
            last_end: None,
        }
    }
}

impl RobotIo for Paced {
    fn spec(&self) -> &RobotSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        let obs = self.inner.reset(seed)?;
        self.episode = Some(self.log.with(|l| {
            l.push(PacedEpisode {
                seed,
                ..PacedEpisode::default()
            });
            l.len() - 1
        }));
        (self.first_call, self.last_end) = (None, None);
        Ok(obs)
    }

    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        let call = Instant::now();
        let waited = self.last_end.map_or(0.0, |end| ms(call - end));
        let out = self.inner.act(action)?;
        if let Some(rest) = (call + self.period).checked_duration_since(Instant::now()) {
            std::thread::sleep(rest);
        }
        let end = Instant::now();
        let first = *self.first_call.get_or_insert(call);
        self.last_end = Some(end);
        if let Some(i) = self.episode {
            self.log.with(|l| {
                let e = &mut l[i];
                e.wait_ms += waited;
                e.wall_ms = ms(end - first);
                e.actions.push(action.to_vec());
            });
        }
        Ok(out)
    }

    fn safe_stop(&mut self) -> Result<()> {
        self.inner.safe_stop()
    }
}

/// One episode as the rollout recorded it and the robot saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedEpisode {
    /// The rollout's record (chunks, latencies, success).
    pub record: EpisodeRecord,
    /// What the paced robot saw.
    pub robot: PacedEpisode,
}

impl PairedEpisode {
    /// Chunks after the first: the hand-overs the robot may wait for.
    pub fn hand_overs(&self) -> usize {
        self.record.chunks.len().saturating_sub(1)
    }

    /// Largest action change (max over dimensions) at each hand-over (the
    /// first action of every chunk after the first) and at every other step.
    pub fn jumps(&self) -> (Vec<f64>, Vec<f64>) {
        let starts: Vec<usize> = self.record.chunks.iter().skip(1).map(|c| c.step).collect();
        let a = &self.robot.actions;
        let (mut hand, mut inner) = (Vec::new(), Vec::new());
        for t in 1..a.len() {
            let d = a[t]
                .iter()
                .zip(&a[t - 1])
                .map(|(x, y)| f64::from((x - y).abs()))
                .fold(0.0, f64::max);
            if starts.contains(&t) {
                hand.push(d);
            } else {
                inner.push(d);
            }
        }
        (hand, inner)
    }
}

/// Joins a run's records with its robot log, by reset seed.
///
/// # Errors
/// A record without a logged episode (the robot was not the paced one).
pub fn pair(records: Vec<EpisodeRecord>, log: Vec<PacedEpisode>) -> Result<Vec<PairedEpisode>> {
    records
        .into_iter()
        .map(|record| {
            let robot = log
                .iter()
                .rev()
                .find(|e| e.seed == record.seed)
                .cloned()
                .ok_or_else(|| {
                    VadfError::invalid(
                        "bench pipeline",
                        format!("episode of seed {} ran on no paced robot", record.seed),
                    )
                })?;
            Ok(PairedEpisode { record, robot })
        })
        .collect()
}

/// One rollout mode of one variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModeRow {
    /// `sequential` or `pipelined (lead L, blend B)`.
    pub mode: String,
    /// Episodes.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// Wilson's 95% interval of the success rate.
    pub success_ci: [f64; 2],
    /// Policy latency per chunk, ms (over chunks).
    pub policy_ms: MeanStd,
    /// The robot's wait per hand-over, ms (over episodes with a hand-over).
    pub wait_ms: MeanStd,
    /// Wall time per episode, s.
    pub episode_s: MeanStd,
    /// Action change at the hand-overs (over hand-overs).
    pub hand_over_jump: MeanStd,
    /// Action change at the other steps, inside chunks (over those steps).
    pub step_in_chunk: MeanStd,
    /// The largest action change at a hand-over.
    pub max_hand_over_jump: f64,
    /// The largest action change inside a chunk.
    pub max_step_in_chunk: f64,
}

impl ModeRow {
    /// The row of `episodes` run as `mode`.
    pub fn of(mode: &str, episodes: &[PairedEpisode]) -> Self {
        let successes = episodes.iter().filter(|e| e.record.success).count();
        let policy: Vec<f64> = episodes
            .iter()
            .flat_map(|e| e.record.chunks.iter().map(|c| c.latency_ms))
            .collect();
        let wait: Vec<f64> = episodes
            .iter()
            .filter(|e| e.hand_overs() > 0)
            .map(|e| e.robot.wait_ms / e.hand_overs() as f64)
            .collect();
        let wall: Vec<f64> = episodes.iter().map(|e| e.robot.wall_ms / 1e3).collect();
        let (mut hand, mut inner) = (Vec::new(), Vec::new());
        for e in episodes {
            let (h, i) = e.jumps();
            hand.extend(h);
            inner.extend(i);
        }
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        ModeRow {
            mode: mode.to_string(),
            episodes: episodes.len(),
            successes,
            success_ci: wilson(successes, episodes.len()),
            policy_ms: MeanStd::of(&policy),
            wait_ms: MeanStd::of(&wait),
            episode_s: MeanStd::of(&wall),
            hand_over_jump: MeanStd::of(&hand),
            step_in_chunk: MeanStd::of(&inner),
            max_hand_over_jump: max(&hand),
            max_step_in_chunk: max(&inner),
        }
    }

    /// Success rate.
    pub fn success(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }
}

/// One variant's pipelined rollout judged against its sequential one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineVerdict {
    /// The variant's label.
    pub variant: String,
    /// The sequential rollout.
    pub sequential: ModeRow,
    /// The pipelined rollout.
    pub pipelined: ModeRow,
    /// Pipelined wait per hand-over / sequential (pooled over episodes).
    pub wait_ratio: f64,
    /// Paired bootstrap 95% interval of [`PipelineVerdict::wait_ratio`].
    pub wait_ratio_ci: [f64; 2],
    /// Newcombe's 95% interval of success(pipelined) − success(sequential).
    pub success_difference: [f64; 2],
    /// The interval's upper end is at most [`WAIT_SHARE`].
    pub wait_hidden: bool,
    /// The success interval reaches 0 or above.
    pub as_successful: bool,
    /// Mean hand-over jump, pipelined / sequential (pooled over episodes).
    pub jump_ratio: f64,
    /// Paired bootstrap 95% interval of [`PipelineVerdict::jump_ratio`].
    pub jump_ratio_ci: [f64; 2],
    /// The jump interval reaches 1 or below: not significantly rougher.
    pub smooth: bool,
    /// All three.
    pub met: bool,
}

impl PipelineVerdict {
    /// Judges `pipelined` against `sequential`, episodes in the same seed order.
    ///
    /// # Errors
    /// The runs are not paired (other lengths or seeds).
    pub fn judge(
        variant: &str,
        mode: &str,
        sequential: &[PairedEpisode],
        pipelined: &[PairedEpisode],
    ) -> Result<Self> {
        let paired = sequential.len() == pipelined.len()
            && sequential
                .iter()
                .zip(pipelined)
                .all(|(s, p)| s.record.seed == p.record.seed);
        if !paired {
            return Err(VadfError::invalid(
                "bench pipeline",
                "the two rollouts must run the same seeds in the same order",
            ));
        }
        let per_hand_over = |eps: &[PairedEpisode], idx: &[usize]| {
            let wait: f64 = idx.iter().map(|&i| eps[i].robot.wait_ms).sum();
            let n: usize = idx.iter().map(|&i| eps[i].hand_overs()).sum();
            wait / n as f64
        };
        let ratio = |idx: &[usize]| per_hand_over(pipelined, idx) / per_hand_over(sequential, idx);
        let all: Vec<usize> = (0..sequential.len()).collect();
        let wait_ratio = ratio(&all);
        let wait_ratio_ci = paired_bootstrap(all.len(), BOOTSTRAP_RESAMPLES, 0, ratio);
        // Per episode: (sum of hand-over jumps, hand-overs).
        let jumps = |eps: &[PairedEpisode]| -> Vec<(f64, usize)> {
            eps.iter()
                .map(|e| {
                    let h = e.jumps().0;
                    (h.iter().sum(), h.len())
                })
                .collect()
        };
        let (js, jp) = (jumps(sequential), jumps(pipelined));
        let mean_jump = |j: &[(f64, usize)], idx: &[usize]| {
            let (sum, n) = idx
                .iter()
                .fold((0.0, 0), |(s, n), &i| (s + j[i].0, n + j[i].1));
            sum / n as f64
        };
        let jump = |idx: &[usize]| mean_jump(&jp, idx) / mean_jump(&js, idx);
        let jump_ratio = jump(&all);
        let jump_ratio_ci = paired_bootstrap(all.len(), BOOTSTRAP_RESAMPLES, 1, jump);
        let (seq, pip) = (
            ModeRow::of("sequential", sequential),
            ModeRow::of(mode, pipelined),
        );
        let success_difference =
            difference(pip.successes, pip.episodes, seq.successes, seq.episodes);
        // NaN (no hand-over, or a sequential robot that never waited) is not hidden.
        let wait_hidden = wait_ratio_ci[1] <= WAIT_SHARE;
        let as_successful = success_difference[1] >= 0.0;
        // NaN (no hand-over to compare) is not smooth.
        let smooth = jump_ratio_ci[0] <= 1.0;
        Ok(PipelineVerdict {
            variant: variant.to_string(),
            met: wait_hidden && as_successful && smooth,
            sequential: seq,
            pipelined: pip,
            wait_ratio,
            wait_ratio_ci,
            success_difference,
            wait_hidden,
            as_successful,
            jump_ratio,
            jump_ratio_ci,
            smooth,
        })
    }
}

/// The benchmark's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineBench {
    /// The checkpoint evaluated.
    pub checkpoint: PathBuf,
    /// Episodes per variant and mode.
    pub episodes: usize,
    /// First reset seed.
    pub first_seed: u64,
    /// Wall time per robot step, ms.
    pub period_ms: f64,
    /// The pipeline run.
    pub pipeline: PipelineOptions,
    /// One per variant.
    pub verdicts: Vec<PipelineVerdict>,
}

impl PipelineBench {
    /// The report: the rows of both modes per variant, then each verdict.
    pub fn markdown(&self) -> String {
        let pct = |x: f64| format!("{:.1}", 100.0 * x);
        let mut s = format!(
            "# Pipelined inference against the sequential rollout\n\nCheckpoint `{}`; {} episodes per variant and rollout (reset seeds {}..{}), the same seeds and noise in both; the robot paced to {:.0} ms per step of wall time. Pipeline: the next chunk predicted {} steps before the current one ends, {} actions blended at the hand-over.\n\nRobot wait: the time between the end of one step and the call of the next, per hand-over (the first chunk, before the robot starts, is not counted). Jumps: the largest change of one action dimension from one step to the next, at the hand-overs and at the steps inside chunks. Met: wait ≤ {:.0}% of the sequential rollout's (upper end of the paired bootstrap 95% interval), success not significantly lower (Newcombe 95%), hand-overs not significantly rougher (the interval of the mean hand-over jump, pipelined / sequential, reaches 1).\n\n| variant | rollout | success [95%] | Δ success vs sequential [95%] | policy ms/chunk | robot wait ms/hand-over | episode s | hand-over jump mean / max | step in a chunk mean / max |\n|---|---|---|---|---:|---:|---:|---:|---:|\n",
            self.checkpoint.display(),
            self.episodes,
            self.first_seed,
            self.first_seed + self.episodes as u64 - 1,
            self.period_ms,
            self.pipeline.lead_steps,
            self.pipeline.blend_steps,
            100.0 * WAIT_SHARE,
        );
        for v in &self.verdicts {
            for (r, delta) in [
                (&v.sequential, "—".to_string()),
                (
                    &v.pipelined,
                    format!(
                        "[{}, {}]",
                        pct(v.success_difference[0]),
                        pct(v.success_difference[1])
                    ),
                ),
            ] {
                s.push_str(&format!(
                    "| {} | {} | {}% [{}, {}] | {} | {:.1} ± {:.1} | {:.1} ± {:.1} | {:.1} | {:.3} / {:.3} | {:.3} / {:.3} |\n",
                    v.variant,
                    r.mode,
                    pct(r.success()),
                    pct(r.success_ci[0]),
                    pct(r.success_ci[1]),
                    delta,
                    r.policy_ms.mean,
                    r.policy_ms.std,
                    r.wait_ms.mean,
                    r.wait_ms.std,
                    r.episode_s.mean,
                    r.hand_over_jump.mean,
                    r.max_hand_over_jump,
                    r.step_in_chunk.mean,
                    r.max_step_in_chunk,
                ));
            }
        }
        s.push('\n');
        let yes = |b: bool, y: &str, n: &str| if b { y.to_string() } else { format!("**{n}**") };
        for v in &self.verdicts {
            s.push_str(&format!(
                "- **{}**: robot wait {:.3}× the sequential rollout's [{:.3}, {:.3}] ({}); Δ success [{}, {}] points ({}); mean hand-over jump {:.2}× the sequential rollout's [{:.2}, {:.2}] ({}) → {}\n",
                v.variant,
                v.wait_ratio,
                v.wait_ratio_ci[0],
                v.wait_ratio_ci[1],
                yes(v.wait_hidden, "hidden", "not hidden"),
                pct(v.success_difference[0]),
                pct(v.success_difference[1]),
                yes(v.as_successful, "not lower", "lower"),
                v.jump_ratio,
                v.jump_ratio_ci[0],
                v.jump_ratio_ci[1],
                yes(v.smooth, "not rougher", "rougher"),
                if v.met { "met" } else { "**not met**" },
            ));
        }
        s
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct PipelineBenchOptions {
    /// Episodes per variant and mode.
    pub episodes: usize,
    /// Variant labels (empty: every variant of the config).
    pub variants: Vec<String>,
    /// Lead steps of the pipeline (default: the config's `[eval] pipeline`, else [`DEFAULT_PIPELINE`]'s).
    pub lead_steps: Option<usize>,
    /// Blended actions (default: the config's, else [`DEFAULT_PIPELINE`]'s).
    pub blend_steps: Option<usize>,
    /// Wall time per robot step (default: the robot's control period).
    pub period_ms: Option<f64>,
}

/// `[eval]` of `t` with the bench's settings: one episode at a time per
/// worker, the pipeline or none, only the variant `label` (if any).
fn set_eval(
    t: &mut toml::Table,
    pipeline: Option<PipelineOptions>,
    label: Option<&str>,
) -> Result<()> {
    let eval = t
        .get_mut("eval")
        .and_then(toml::Value::as_table_mut)
        .ok_or_else(|| VadfError::invalid("[eval]", "must be a table"))?;
    eval.insert("batch".into(), toml::Value::Integer(1));
    match pipeline {
        Some(p) => {
            let v = toml::Value::try_from(p)
                .map_err(|e| VadfError::invalid("eval.pipeline", e.to_string()))?;
            eval.insert("pipeline".into(), v);
        }
        None => {
            eval.remove("pipeline");
        }
    }
    if let (Some(label), Some(toml::Value::Array(vs))) = (label, eval.get_mut("variants")) {
        vs.retain(|v| v.get("label").and_then(toml::Value::as_str) == Some(label));
    }
    Ok(())
}

/// Runs every chosen variant of `config` on `checkpoint`, sequential then
/// pipelined, each robot paced; writes `bench-pipeline.md`/`.json` into `out`.
pub fn bench_pipeline(
    config: &Path,
    checkpoint: &Path,
    opts: &PipelineBenchOptions,
    out: &Path,
    allow: &vadf_runtime::AllowList,
) -> Result<PipelineBench> {
    use super::hvts::compose;
    let base = compose(config, opts.episodes, out, allow, |_| Ok(()))?;
    let eval = vadf_runtime::eval::eval_options(&base)?;
    let given = eval.pipeline.unwrap_or(DEFAULT_PIPELINE);
    let pipeline = PipelineOptions {
        lead_steps: opts.lead_steps.unwrap_or(given.lead_steps),
        blend_steps: opts.blend_steps.unwrap_or(given.blend_steps),
    };
    pipeline.validate(base.config.policy.horizon)?;
    let all: Vec<String> = eval.variants.iter().map(|v| v.label.clone()).collect();
    let labels: Vec<Option<String>> = if all.is_empty() {
        if let Some(l) = opts.variants.first() {
            return Err(VadfError::invalid(
                "--variant",
                format!("`{l}`: the config has no [[eval.variants]]; leave --variant out"),
            ));
        }
        vec![None]
    } else if opts.variants.is_empty() {
        all.iter().cloned().map(Some).collect()
    } else {
        for l in &opts.variants {
            if !all.contains(l) {
                return Err(VadfError::invalid(
                    "--variant",
                    format!(
                        "no variant labelled `{l}`; the config's: {}",
                        all.join(", ")
                    ),
                ));
            }
        }
        opts.variants.iter().cloned().map(Some).collect()
    };
    let period_ms = match opts.period_ms {
        Some(p) if p.is_finite() && p > 0.0 => p,
        Some(p) => {
            return Err(VadfError::invalid(
                "--period-ms",
                format!("{p} is out of range; valid: > 0"),
            ))
        }
        None => {
            let robot = base
                .registry
                .build_robot(&base.context("robot")?, base.require("robot", "the bench")?)?;
            1e3 / robot.spec().control_hz
        }
    };
    let period = Duration::from_secs_f64(period_ms / 1e3);
    let mode = format!(
        "pipelined (lead {}, blend {})",
        pipeline.lead_steps, pipeline.blend_steps
    );
    let mut verdicts = Vec::new();
    for (i, label) in labels.iter().enumerate() {
        let run = |p: Option<PipelineOptions>, name: &str| -> Result<Vec<PairedEpisode>> {
            let dir = out.join(format!("variant-{i}-{name}"));
            let comp = compose(config, opts.episodes, &dir, allow, |t| {
                set_eval(t, p, label.as_deref())
            })?;
            let log = Arc::new(PaceLog::default());
            let wrap = |robot: Box<dyn RobotIo>| -> vadf_runtime::Result<Box<dyn RobotIo>> {
                Ok(Box::new(Paced::new(robot, period, log.clone())))
            };
            let mut results =
                vadf_runtime::eval::evaluate_with(&comp, checkpoint, &wrap, |_, _| {})?;
            let records = results.pop().map(|r| r.episodes).unwrap_or_default();
            pair(records, log.take())
        };
        let seq = run(None, "sequential")?;
        let pip = run(Some(pipeline), "pipelined")?;
        let name = label.as_deref().unwrap_or("default");
        verdicts.push(PipelineVerdict::judge(name, &mode, &seq, &pip)?);
    }
    let bench = PipelineBench {
        checkpoint: checkpoint.to_path_buf(),
        episodes: opts.episodes,
        first_seed: eval.first_seed,
        period_ms,
        pipeline,
        verdicts,
    };
    crate::report::write_text(&out.join("bench-pipeline.md"), &bench.markdown())?;
    crate::report::write_json(&out.join("bench-pipeline.json"), &bench)?;
    Ok(bench)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vadf_runtime::rollout::ChunkRecord;

    /// An episode of `chunks` chunks of 4 steps each; the robot waited
    /// `wait_ms` in all; actions step by 0.1 inside a chunk and by `jump` at hand-overs.
    fn episode(seed: u64, success: bool, wait_ms: f64, jump: f32) -> PairedEpisode {
        let chunks = 3;
        let record = EpisodeRecord {
            seed,
            success,
            early_success: success,
            steps: 4 * chunks,
            max_reward: 0.0,
            chunks: (0..chunks)
                .map(|c| ChunkRecord {
                    step: 4 * c,
                    stage: None,
                    true_stage: None,
                    n_action_steps: 4,
                    n_denoise_steps: 10,
                    latency_ms: 20.0,
                    scheduler_ms: 0.0,
                    stall_ms: 0.0,
                    skipped_actions: 0,
                    note: None,
                })
                .collect(),
        };
        let mut a = 0.0f32;
        let actions = (0..4 * chunks)
            .map(|t| {
                if t > 0 {
                    a += if t % 4 == 0 { jump } else { 0.1 };
                }
                vec![a, 0.0]
            })
            .collect();
        PairedEpisode {
            record,
            robot: PacedEpisode {
                seed,
                wait_ms,
                wall_ms: 1200.0,
                actions,
            },
        }
    }

    fn run(n: usize, successes: usize, wait_ms: f64, jump: f32) -> Vec<PairedEpisode> {
        (0..n)
            .map(|i| episode(i as u64, i < successes, wait_ms, jump))
            .collect()
    }

    #[test]
    fn jumps_split_hand_overs_from_steps_inside_chunks() {
        let (hand, inner) = episode(0, true, 0.0, 0.5).jumps();
        assert_eq!(hand.len(), 2);
        assert!(hand.iter().all(|d| (d - 0.5).abs() < 1e-6), "{hand:?}");
        assert_eq!(inner.len(), 9);
        assert!(inner.iter().all(|d| (d - 0.1).abs() < 1e-6), "{inner:?}");
    }

    #[test]
    fn a_hidden_smooth_equally_successful_pipeline_is_met() {
        let seq = run(20, 15, 2.0 * 40.0, 0.05);
        let pip = run(20, 15, 2.0 * 0.5, 0.05);
        let v = PipelineVerdict::judge("v", "pipelined", &seq, &pip).unwrap();
        assert!((v.wait_ratio - 0.5 / 40.0).abs() < 1e-9, "{}", v.wait_ratio);
        assert!(
            v.wait_hidden && v.as_successful && v.smooth && v.met,
            "{v:?}"
        );
        assert!((v.sequential.wait_ms.mean - 40.0).abs() < 1e-9);
    }

    #[test]
    fn the_verdict_fails_on_a_wait_a_success_drop_or_a_jump() {
        let seq = run(20, 15, 80.0, 0.05);
        // The robot still waits a third of the sequential time.
        let v = PipelineVerdict::judge("v", "p", &seq, &run(20, 15, 26.0, 0.05)).unwrap();
        assert!(!v.wait_hidden && !v.met, "{v:?}");
        // Hidden but far less successful.
        let v = PipelineVerdict::judge("v", "p", &seq, &run(20, 2, 1.0, 0.05)).unwrap();
        assert!(v.wait_hidden && !v.as_successful && !v.met, "{v:?}");
        // Hidden, as successful, but every hand-over jumps 6x the sequential ones.
        let v = PipelineVerdict::judge("v", "p", &seq, &run(20, 15, 1.0, 0.3)).unwrap();
        assert!((v.jump_ratio - 6.0).abs() < 1e-4, "{}", v.jump_ratio);
        assert!(
            v.wait_hidden && v.as_successful && !v.smooth && !v.met,
            "{v:?}"
        );
        // A sequential robot that never waited gives no ratio: not hidden.
        let v = PipelineVerdict::judge("v", "p", &run(20, 15, 0.0, 0.05), &run(20, 15, 0.0, 0.05))
            .unwrap();
        assert!(!v.wait_hidden, "{v:?}");
    }

    #[test]
    fn unpaired_runs_are_refused() {
        let seq = run(3, 1, 80.0, 0.05);
        let mut pip = run(3, 1, 1.0, 0.05);
        pip[2].record.seed = 9;
        assert!(PipelineVerdict::judge("v", "p", &seq, &pip).is_err());
        assert!(PipelineVerdict::judge("v", "p", &seq, &pip[..2]).is_err());
    }

    #[test]
    fn a_record_without_its_robot_episode_is_an_error() {
        let e = episode(4, true, 0.0, 0.1);
        let err = pair(vec![e.record], Vec::new()).unwrap_err().to_string();
        assert!(err.contains("seed 4"), "{err}");
    }
}
