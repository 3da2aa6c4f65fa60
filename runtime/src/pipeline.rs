//! Pipelined inference (`[eval] pipeline`): the next chunk is denoised on a
//! worker thread while the robot executes the last `lead_steps` actions of
//! the current one, so it does not stand still for inference; the new chunk,
//! predicted from the observations of `lead_steps` ago, skips the actions of
//! the steps executed meanwhile, and its first `blend_steps` actions are
//! blended with the current chunk's own prediction for those steps, so the
//! hand-over does not jump.
//!
//! Blending at step i of the new chunk (0-based, i < `blend_steps`):
//! `a = (1 − w)·old + w·new` with `w = (i + 1) / (blend_steps + 1)`, where
//! `old` is the current chunk's action for that step, when it has one.
//! The scheduler plans the next chunk when its prediction starts, from what it
//! has observed by then.
use std::time::Instant;

use serde::{Deserialize, Serialize};
use vadf_api::{ActionChunk, RobotIo, Scheduler};

use crate::error::{Result, RuntimeError};
use crate::rollout::{caught, elapsed_ms, stopped_after, ChunkPolicy, EpisodeRecord, EpisodeRun};

/// `[eval] pipeline`: how far ahead the next chunk is predicted and how
/// many actions are blended at the hand-over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineOptions {
    /// Actions of the current chunk still to execute when the next chunk's
    /// prediction starts (≥ 1). The policy's latency is hidden when it is at
    /// most this many control periods.
    pub lead_steps: usize,
    /// Actions of the new chunk blended with the current one's (0: none).
    #[serde(default)]
    pub blend_steps: usize,
}

impl PipelineOptions {
    /// Range checks; errors name the key.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        if self.lead_steps == 0 || self.lead_steps >= horizon {
            return Err(RuntimeError::invalid(
                "eval.pipeline.lead_steps",
                format!(
                    "{} is out of range; valid: 1 ..< horizon ({horizon})",
                    self.lead_steps
                ),
            ));
        }
        if self.blend_steps >= horizon {
            return Err(RuntimeError::invalid(
                "eval.pipeline.blend_steps",
                format!(
                    "{} is out of range; valid: 0 ..< horizon ({horizon})",
                    self.blend_steps
                ),
            ));
        }
        Ok(())
    }
}

/// The action executed at step `i` of a new chunk: `new` blended with the
/// previous chunk's `old` prediction for that step (see the module docs).
pub fn blend(new: &[f32], old: Option<&Vec<f32>>, i: usize, blend_steps: usize) -> Vec<f32> {
    match old {
        Some(old) if i < blend_steps && old.len() == new.len() => {
            let w = (i + 1) as f32 / (blend_steps + 1) as f32;
            new.iter()
                .zip(old)
                .map(|(n, o)| (1.0 - w) * o + w * n)
                .collect()
        }
        _ => new.to_vec(),
    }
}

/// [`crate::rollout::run_episode`], pipelined: the robot is safe-stopped
/// whatever happens; a panic of the policy on its worker thread comes back
/// as an error.
pub fn run_episode_pipelined(
    robot: &mut dyn RobotIo,
    policy: &mut (dyn ChunkPolicy + Send),
    scheduler: &mut dyn Scheduler,
    seed: u64,
    max_steps: Option<usize>,
    opts: PipelineOptions,
) -> Result<EpisodeRecord> {
    stopped_after(robot, |robot| {
        pipelined(robot, policy, scheduler, seed, max_steps, opts)
    })
}

/// A prediction on the worker: the chunk and the call's wall time.
type Predicted = (Result<ActionChunk>, f64);

fn pipelined(
    robot: &mut dyn RobotIo,
    policy: &mut (dyn ChunkPolicy + Send),
    scheduler: &mut dyn Scheduler,
    seed: u64,
    max_steps: Option<usize>,
    opts: PipelineOptions,
) -> Result<EpisodeRecord> {
    let n_obs = policy.n_obs_steps();
    let mut run = EpisodeRun::start(robot, scheduler, seed, max_steps, n_obs)?;
    let Some(first) = run.plan(scheduler)? else {
        return Ok(run.finish());
    };
    // The first chunk: nothing to execute meanwhile.
    let t0 = Instant::now();
    let window = run.window();
    let mut chunk = caught("the policy in `predict`", || policy.predict(&window, first))?;
    let mut latency = elapsed_ms(t0);
    let (mut stall, mut skip) = (latency, 0);
    let mut old: Vec<Vec<f32>> = Vec::new();
    loop {
        let mut record = run.begin(&chunk, skip, latency)?;
        record.stall_ms = stall;
        let from = n_obs - 1 + skip;
        let n_a = record.n_action_steps;
        let launch_at = n_a.saturating_sub(opts.lead_steps);
        let mut next: Option<(usize, Predicted)> = None;
        let mut over = false;
        let mut waited = 0.0;
        std::thread::scope(|s| -> Result<()> {
            let mut worker = None;
            // Lent to the worker once, at `launch_at`.
            let mut lend = Some(&mut *policy);
            for i in 0..n_a {
                if i == launch_at {
                    let policy = lend.take();
                    if let (Some(policy), Some(budget)) = (policy, run.plan(scheduler)?) {
                        let window = run.window();
                        let at = run.steps();
                        worker = Some((
                            at,
                            s.spawn(move || {
                                let t = Instant::now();
                                let r = caught("the policy in `predict`", || {
                                    policy.predict(&window, budget)
                                });
                                (r, elapsed_ms(t))
                            }),
                        ));
                    }
                }
                let action = blend(&chunk.actions[from + i], old.get(i), i, opts.blend_steps);
                if run.step(robot, scheduler, &action)? {
                    over = true;
                    break;
                }
            }
            if let Some((at, h)) = worker {
                let t = Instant::now();
                let got = h.join().map_err(|p| vadf_api::VadfError::Panicked {
                    plugin: "the policy's worker thread".into(),
                    message: vadf_api::error::panic_message(&*p),
                })?;
                waited = elapsed_ms(t);
                next = Some((at, got));
            }
            Ok(())
        })?;
        // The current chunk's own prediction for the steps after the hand-over.
        old = chunk
            .actions
            .get(from + n_a..)
            .map(<[_]>::to_vec)
            .unwrap_or_default();
        let at_end = run.steps();
        run.end(record);
        match next {
            Some((at, (r, ms))) if !over => {
                chunk = r?;
                latency = ms;
                stall = waited;
                skip = at_end - at;
            }
            _ => return Ok(run.finish()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blending_ramps_from_the_old_chunk_to_the_new() {
        let old = vec![0.0f32, 10.0];
        let new = [3.0f32, 1.0];
        let close = |a: Vec<f32>, b: [f32; 2]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(blend(&new, Some(&old), 0, 2), [1.0, 7.0]));
        assert!(close(blend(&new, Some(&old), 1, 2), [2.0, 4.0]));
        assert_eq!(
            blend(&new, Some(&old), 2, 2),
            new.to_vec(),
            "after blend_steps: the new chunk"
        );
        assert_eq!(
            blend(&new, None, 0, 2),
            new.to_vec(),
            "no old prediction for that step"
        );
        assert_eq!(
            blend(&new, Some(&old), 0, 0),
            new.to_vec(),
            "blend_steps = 0"
        );
    }
}
