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
    /// How long the robot stood still waiting for this chunk, milliseconds:
    /// the whole policy call when chunks are predicted in turn, only what
    /// the call took beyond the actions executed meanwhile when pipelined
    /// (`[eval] pipeline`).
    #[serde(default)]
    pub stall_ms: f64,
    /// Actions of the chunk skipped because they belonged to steps executed
    /// while it was predicted (0 unless pipelined).
    #[serde(default)]
    pub skipped_actions: usize,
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
    stopped_after(robot, |robot| {
        episode_inner(robot, policy, scheduler, seed, max_steps)
    })
}

/// Runs the control loop `body`, then safe-stops the robot whatever
/// happened (an error or a panic of the loop included).
pub(crate) fn stopped_after(
    robot: &mut dyn RobotIo,
    body: impl FnOnce(&mut dyn RobotIo) -> Result<EpisodeRecord>,
) -> Result<EpisodeRecord> {
    let name = robot.spec().name.clone();
    let result = caught("the control loop", || body(&mut *robot));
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
pub(crate) fn caught<T, E: Into<RuntimeError>>(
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
    let mut run = EpisodeRun::start(robot, scheduler, seed, max_steps, policy.n_obs_steps())?;
    while let Some(budget) = run.plan(scheduler)? {
        let window = run.window();
        let t0 = Instant::now();
        let chunk = caught("the policy in `predict`", || {
            policy.predict(&window, budget)
        })?;
        run.execute(robot, scheduler, &chunk, elapsed_ms(t0))?;
    }
    Ok(run.finish())
}

/// One episode in progress, advanced a chunk at a time by its caller: the
/// sequential loop above, or a batched evaluation that denoises the chunks
/// of several episodes together. The caller safe-stops the robot.
pub struct EpisodeRun {
    rec: EpisodeRecord,
    history: VecDeque<Observation>,
    limit: usize,
    n_obs: usize,
    act_label: String,
    true_stage: Option<usize>,
    /// Scheduler time not yet attributed to a chunk.
    scheduler_ms: f64,
    /// The plan of the chunk being predicted.
    pending: Option<vadf_api::ChunkPlan>,
    done: bool,
}

impl EpisodeRun {
    /// Resets the scheduler and the robot (seed `seed`) and observes the
    /// first observation; `max_steps` caps the robot's own step limit.
    pub fn start(
        robot: &mut dyn RobotIo,
        scheduler: &mut dyn Scheduler,
        seed: u64,
        max_steps: Option<usize>,
        n_obs: usize,
    ) -> Result<Self> {
        let spec = robot.spec().clone();
        let limit = max_steps
            .unwrap_or(spec.max_steps)
            .min(spec.max_steps.max(1));
        scheduler.reset(seed)?;
        let first = caught(&format!("robot `{}` in `reset`", spec.name), || {
            robot.reset(seed)
        })?;
        let t = Instant::now();
        scheduler.observe(0, &first)?;
        Ok(EpisodeRun {
            rec: EpisodeRecord {
                seed,
                success: false,
                early_success: false,
                steps: 0,
                max_reward: 0.0,
                chunks: Vec::new(),
            },
            history: std::iter::repeat_n(first, n_obs).collect(),
            limit,
            n_obs,
            act_label: format!("robot `{}` in `act`", spec.name),
            true_stage: None,
            scheduler_ms: elapsed_ms(t),
            pending: None,
            done: false,
        })
    }

    /// The next chunk's budget from the scheduler, or `None` when the episode is over.
    pub fn plan(&mut self, scheduler: &mut dyn Scheduler) -> Result<Option<Budget>> {
        if self.done || self.rec.steps >= self.limit {
            return Ok(None);
        }
        let t = Instant::now();
        let plan = scheduler.plan(self.rec.steps)?;
        self.scheduler_ms += elapsed_ms(t);
        let budget = plan.budget;
        self.pending = Some(plan);
        Ok(Some(budget))
    }

    /// The last `n_obs_steps` observations, oldest first.
    pub fn window(&self) -> Vec<Observation> {
        self.history.iter().cloned().collect()
    }

    /// Executes the planned `n_action_steps` of `chunk` (predicted in
    /// `latency_ms`, the robot standing still meanwhile), the scheduler
    /// observing every step.
    pub fn execute(
        &mut self,
        robot: &mut dyn RobotIo,
        scheduler: &mut dyn Scheduler,
        chunk: &ActionChunk,
        latency_ms: f64,
    ) -> Result<()> {
        let mut record = self.begin(chunk, 0, latency_ms)?;
        record.stall_ms = latency_ms;
        let start = self.n_obs - 1;
        for action in &chunk.actions[start..start + record.n_action_steps] {
            if self.step(robot, scheduler, action)? {
                break;
            }
        }
        self.end(record);
        Ok(())
    }

    /// Starts the planned chunk: its record, N_a as planned, capped by the
    /// actions `chunk` has from index `n_obs_steps − 1 + skip` (a pipelined
    /// chunk's first `skip` actions are in the past); an error when none is left.
    pub(crate) fn begin(
        &mut self,
        chunk: &ActionChunk,
        skip: usize,
        latency_ms: f64,
    ) -> Result<ChunkRecord> {
        let plan = self.pending.take().ok_or_else(|| {
            RuntimeError::invalid("episode", "execute without a plan: call plan first")
        })?;
        let budget = plan.budget;
        let first = self.n_obs - 1 + skip;
        let left = chunk.actions.len().saturating_sub(first);
        let n_a = match skip {
            0 => budget.n_action_steps,
            _ => budget.n_action_steps.min(left),
        };
        if n_a == 0 || n_a > left {
            return Err(RuntimeError::invalid(
                "budget",
                format!(
                    "n_action_steps {} does not fit a chunk of {} actions from index {first}{}",
                    budget.n_action_steps,
                    chunk.actions.len(),
                    if skip > 0 {
                        " (after the pipeline's lead steps: lower [eval] pipeline.lead_steps)"
                    } else {
                        ""
                    }
                ),
            ));
        }
        let note = match (plan.note, n_a < budget.n_action_steps) {
            (n, false) => n,
            (n, true) => Some(
                n.map(|n| n + "; ").unwrap_or_default()
                    + &format!(
                        "N_a {} capped to {n_a} by the pipeline's lead",
                        budget.n_action_steps
                    ),
            ),
        };
        Ok(ChunkRecord {
            step: self.rec.steps,
            stage: plan.stage,
            true_stage: self.true_stage,
            n_action_steps: n_a,
            n_denoise_steps: budget.n_denoise_steps,
            latency_ms,
            scheduler_ms: 0.0,
            stall_ms: 0.0,
            skipped_actions: skip,
            note,
        })
    }

    /// Executes one action, the scheduler observing its outcome; true when
    /// the episode is over.
    pub(crate) fn step(
        &mut self,
        robot: &mut dyn RobotIo,
        scheduler: &mut dyn Scheduler,
        action: &[f32],
    ) -> Result<bool> {
        let rec = &mut self.rec;
        let out = caught(&self.act_label, || robot.act(action))?;
        rec.steps += 1;
        rec.max_reward = rec.max_reward.max(out.reward);
        self.true_stage = out.true_stage;
        let t = Instant::now();
        scheduler.observe(rec.steps, &out.observation)?;
        self.scheduler_ms += elapsed_ms(t);
        self.history.pop_front();
        self.history.push_back(out.observation);
        if out.success && !rec.success {
            rec.success = true;
            rec.early_success = rec.steps <= self.limit / 2;
        }
        if out.done || rec.steps >= self.limit {
            self.done = true;
        }
        Ok(self.done)
    }

    /// Books a chunk begun with [`EpisodeRun::begin`] (the scheduler time since the last one).
    pub(crate) fn end(&mut self, mut record: ChunkRecord) {
        record.scheduler_ms = std::mem::take(&mut self.scheduler_ms);
        self.rec.chunks.push(record);
    }

    /// Steps executed so far.
    pub(crate) fn steps(&self) -> usize {
        self.rec.steps
    }

    /// The episode's record.
    pub fn finish(self) -> EpisodeRecord {
        self.rec
    }
}

pub(crate) fn elapsed_ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}
