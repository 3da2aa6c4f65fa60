//! The receding-horizon control loop with per-chunk budgets.
//!
//! Each chunk: the scheduler picks a [`Budget`]; the policy denoises a chunk
//! from the last `n_obs_steps` observations with `n_denoise_steps`; the loop
//! executes `n_action_steps` actions of it starting at index
//! `n_obs_steps - 1`. The scheduler sees every observation and never blocks
//! (HVTS runs its oracle in the background). The robot is brought to a safe
//! stop on every exit path, errors and panics included: a panic in the
//! policy, the robot or the scheduler is caught and comes back as
//! [`vadf_api::VadfError::Panicked`] after the stop.
use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use vadf_api::error::panic_message;
use vadf_api::{ActionChunk, Budget, Observation, RobotIo, Scheduler, VadfError};

use crate::error::{Result, RuntimeError};

/// Anything that turns an observation window into an action chunk.
pub trait ChunkPolicy {
    /// Observation steps the policy conditions on.
    fn n_obs_steps(&self) -> usize;
    /// Predicts a chunk from `history` (exactly `n_obs_steps` entries, oldest first).
    fn predict(&mut self, history: &[Observation], budget: Budget) -> Result<ActionChunk>;
}

/// One chunk as it was executed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkRecord {
    /// Control step at which the chunk started.
    pub step: usize,
    /// Stage the scheduler believed current.
    pub stage: Option<String>,
    /// Ground-truth stage at the chunk start, when the robot reports one.
    pub true_stage: Option<usize>,
    /// Executed action steps planned (N_a).
    pub n_action_steps: usize,
    /// Denoising steps (N_d).
    pub n_denoise_steps: usize,
    /// Wall time of the policy call, milliseconds.
    pub latency_ms: f64,
    /// Wall time of the scheduler on the control thread for this chunk,
    /// milliseconds: its `plan` call and the `observe` calls of the steps the
    /// chunk executed (a blocking stage oracle's classification shows here).
    #[serde(default)]
    pub scheduler_ms: f64,
    /// Scheduler note (fallbacks, late oracle).
    pub note: Option<String>,
}

/// One episode's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Reset seed.
    pub seed: u64,
    /// Task achieved.
    pub success: bool,
    /// Achieved within the first half of the step limit.
    pub early_success: bool,
    /// Control steps taken.
    pub steps: usize,
    /// Highest reward seen.
    pub max_reward: f32,
    /// Every chunk.
    pub chunks: Vec<ChunkRecord>,
}

impl EpisodeRecord {
    /// Total policy time over the episode, milliseconds.
    pub fn inference_ms(&self) -> f64 {
        self.chunks.iter().map(|c| c.latency_ms).sum()
    }

    /// Total control-thread time of the method over the episode: policy and
    /// scheduler, milliseconds (the robot's own stepping is not counted).
    pub fn control_ms(&self) -> f64 {
        self.chunks
            .iter()
            .map(|c| c.latency_ms + c.scheduler_ms)
            .sum()
    }

    /// Mean denoising steps per chunk.
    pub fn mean_denoise_steps(&self) -> f64 {
        if self.chunks.is_empty() {
            return 0.0;
        }
        self.chunks
            .iter()
            .map(|c| c.n_denoise_steps as f64)
            .sum::<f64>()
            / self.chunks.len() as f64
    }
}

/// Runs one episode. The robot is safe-stopped whatever happens, a panic
/// of the policy, the robot or the scheduler included.
pub fn run_episode(
    robot: &mut dyn RobotIo,
    policy: &mut dyn ChunkPolicy,
    scheduler: &mut dyn Scheduler,
    seed: u64,
    max_steps: Option<usize>,
) -> Result<EpisodeRecord> {
    let name = robot.spec().name.clone();
    let result = caught("the control loop", || {
        episode_inner(robot, policy, scheduler, seed, max_steps)
    });
    let stopped = caught(&format!("robot `{name}` in `safe_stop`"), || {
        robot.safe_stop()
    });
    match (result, stopped) {
        (Ok(r), Ok(())) => Ok(r),
        (Ok(_), Err(e)) => Err(e),
        (Err(e), Ok(())) => Err(e),
        (Err(e), Err(stop)) => {
            tracing::error!(error = %stop, "safe stop failed after an episode error");
            Err(e)
        }
    }
}

/// Runs `f`, turning a panic into [`VadfError::Panicked`] naming `what`.
fn caught<T, E: Into<RuntimeError>>(
    what: &str,
    f: impl FnOnce() -> std::result::Result<T, E>,
) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(Into::into),
        Err(p) => Err(VadfError::Panicked {
            plugin: what.to_string(),
            message: panic_message(&*p),
        }
        .into()),
    }
}

fn episode_inner(
    robot: &mut dyn RobotIo,
    policy: &mut dyn ChunkPolicy,
    scheduler: &mut dyn Scheduler,
    seed: u64,
    max_steps: Option<usize>,
) -> Result<EpisodeRecord> {
    let spec = robot.spec().clone();
    let limit = max_steps
        .unwrap_or(spec.max_steps)
        .min(spec.max_steps.max(1));
    let n_obs = policy.n_obs_steps();
    let act_label = format!("robot `{}` in `act`", spec.name);
    scheduler.reset(seed)?;
    let first = caught(&format!("robot `{}` in `reset`", spec.name), || {
        robot.reset(seed)
    })?;
    // Scheduler time not yet attributed to a chunk (the first observation's).
    let t = Instant::now();
    scheduler.observe(0, &first)?;
    let mut scheduler_ms = elapsed_ms(t);
    let mut history: VecDeque<Observation> = std::iter::repeat_n(first, n_obs).collect();
    let mut rec = EpisodeRecord {
        seed,
        success: false,
        early_success: false,
        steps: 0,
        max_reward: 0.0,
        chunks: Vec::new(),
    };
    let mut true_stage = None;
    let mut done = false;
    while !done && rec.steps < limit {
        let t = Instant::now();
        let plan = scheduler.plan(rec.steps)?;
        scheduler_ms += elapsed_ms(t);
        let budget = plan.budget;
        let window: Vec<Observation> = history.iter().cloned().collect();
        let t0 = Instant::now();
        let chunk = caught("the policy in `predict`", || {
            policy.predict(&window, budget)
        })?;
        let latency_ms = elapsed_ms(t0);
        let start = n_obs - 1;
        if budget.n_action_steps == 0 || start + budget.n_action_steps > chunk.actions.len() {
            return Err(RuntimeError::invalid(
                "budget",
                format!(
                    "n_action_steps {} does not fit a chunk of {} actions from index {start}",
                    budget.n_action_steps,
                    chunk.actions.len()
                ),
            ));
        }
        let mut record = ChunkRecord {
            step: rec.steps,
            stage: plan.stage,
            true_stage,
            n_action_steps: budget.n_action_steps,
            n_denoise_steps: budget.n_denoise_steps,
            latency_ms,
            scheduler_ms: 0.0,
            note: plan.note,
        };
        for action in &chunk.actions[start..start + budget.n_action_steps] {
            let out = caught(&act_label, || robot.act(action))?;
            rec.steps += 1;
            rec.max_reward = rec.max_reward.max(out.reward);
            true_stage = out.true_stage;
            let t = Instant::now();
            scheduler.observe(rec.steps, &out.observation)?;
            scheduler_ms += elapsed_ms(t);
            history.pop_front();
            history.push_back(out.observation);
            if out.success && !rec.success {
                rec.success = true;
                rec.early_success = rec.steps <= limit / 2;
            }
            if out.done || rec.steps >= limit {
                done = true;
                break;
            }
        }
        record.scheduler_ms = std::mem::take(&mut scheduler_ms);
        rec.chunks.push(record);
    }
    Ok(rec)
}

fn elapsed_ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}
