//! The plugin traits. Each has built-in implementations in the plugin crates
//! and may be implemented by third parties, statically or in a dynamic library.
use async_trait::async_trait;
use tch::{nn::VarStore, Tensor};

use crate::rng::Rng;
use crate::{
    BudgetRanges, ChunkPlan, ComponentState, DemoTrace, EpisodeBuffer, ObsBatch, Observation,
    PredictionType, Result, RobotSpec, StageBelief, StageBudget, StageQuery, StageTemplate,
    StepOutcome, TaskContext, TrainProgress, VlmReply, VlmRequest,
};

/// The backbone: turns observations into a condition and predicts ε (or x₀)
/// for a noisy action chunk at a timestep.
pub trait Denoiser: Send {
    /// The variables, for optimisers, EMA and checkpoints.
    fn var_store(&self) -> &VarStore;
    /// Mutable access to the variables (loading weights).
    fn var_store_mut(&mut self) -> &mut VarStore;
    /// Encodes `[B, n_obs_steps, ...]` observations into the condition the
    /// backbone expects (its shape is the backbone's business).
    fn encode(&self, obs: &ObsBatch, train: bool) -> Result<Tensor>;
    /// Predicts for `sample` `[B, horizon, action_dim]` at `timesteps` `[B]`
    /// (int64) under `cond`; returns a tensor shaped like `sample`.
    fn predict(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> Result<Tensor>;
    /// Prepares one reverse process under `cond` (what `encode` returned) at
    /// `timesteps` (the scheduler's, in order): what does not change across
    /// its steps is computed once (the timestep tensors; a backbone may also
    /// precompute its conditioning, as DP-C its FiLM terms). The default
    /// calls `predict` (not training) with timestep tensors made here.
    fn prepare(&self, cond: &Tensor, timesteps: &[i64]) -> Result<Box<dyn PreparedDenoiser + '_>> {
        prepare_plain(self, cond, timesteps)
    }
}

/// [`Denoiser::prepare`]'s default, for implementations that prepare only
/// some cases: `predict` with timestep tensors made once.
pub fn prepare_plain<'a, D: Denoiser + ?Sized>(
    denoiser: &'a D,
    cond: &Tensor,
    timesteps: &[i64],
) -> Result<Box<dyn PreparedDenoiser + 'a>> {
    let batch = cond.size().first().copied().unwrap_or(1);
    let timesteps = timesteps
        .iter()
        .map(|&t| Tensor::f_full([batch], t, (tch::Kind::Int64, cond.device())))
        .collect::<std::result::Result<_, _>>()?;
    Ok(Box::new(PlainPrepared {
        denoiser,
        cond: cond.shallow_clone(),
        timesteps,
    }))
}

/// One reverse process of a [`Denoiser`] under one condition ([`Denoiser::prepare`]).
pub trait PreparedDenoiser {
    /// The model output for `sample` `[B, horizon, action_dim]` at step `step`
    /// (an index into the prepared timesteps).
    fn predict(&self, sample: &Tensor, step: usize) -> Result<Tensor>;
}

/// What [`prepare_plain`] returns: `predict` with the step's timestep tensor.
struct PlainPrepared<'a, D: ?Sized> {
    denoiser: &'a D,
    cond: Tensor,
    timesteps: Vec<Tensor>,
}

impl<D: Denoiser + ?Sized> PreparedDenoiser for PlainPrepared<'_, D> {
    fn predict(&self, sample: &Tensor, step: usize) -> Result<Tensor> {
        let t = self.timesteps.get(step).ok_or_else(|| {
            crate::VadfError::invalid(
                "step",
                format!(
                    "{step}: the process was prepared for {} steps",
                    self.timesteps.len()
                ),
            )
        })?;
        self.denoiser.predict(sample, t, &self.cond, false)
    }
}

/// Forward noising and one reverse step. Pure in the step count: every call
/// takes `n_denoise_steps`, because HVTS changes it every chunk.
pub trait NoiseScheduler: Send + Sync {
    /// Training timesteps K.
    fn num_train_timesteps(&self) -> usize;
    /// What the model is trained to predict.
    fn prediction_type(&self) -> PredictionType;
    /// β per training timestep.
    fn betas(&self) -> &[f64];
    /// ᾱ per training timestep.
    fn alphas_cumprod(&self) -> &[f64];
    /// `sqrt(ᾱ_t) x₀ + sqrt(1-ᾱ_t) ε` for per-sample `timesteps` `[B]`.
    fn add_noise(&self, original: &Tensor, noise: &Tensor, timesteps: &Tensor) -> Result<Tensor>;
    /// The descending timesteps of an `n_denoise_steps` reverse process.
    fn timesteps(&self, n_denoise_steps: usize) -> Result<Vec<i64>>;
    /// One reverse step from `timestep` within an `n_denoise_steps` process.
    /// `variance_noise` (shaped like `sample`) is required when
    /// [`NoiseScheduler::needs_variance_noise`] is true and the step adds noise.
    fn step(
        &self,
        model_output: &Tensor,
        timestep: i64,
        sample: &Tensor,
        n_denoise_steps: usize,
        variance_noise: Option<&Tensor>,
    ) -> Result<Tensor>;
    /// Whether `step` draws fresh noise (DDPM) or is deterministic (DDIM, η = 0).
    fn needs_variance_noise(&self) -> bool;
}

/// Draws training timesteps and learns from the per-sample losses (ALN).
pub trait TimestepSampler: Send {
    /// Draws one timestep per sample.
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>>;
    /// Per-sample weights applied to the diffusion loss (1 unless the sampler debiases).
    fn loss_weights(&self, timesteps: &[i64]) -> Vec<f32> {
        vec![1.0; timesteps.len()]
    }
    /// Feeds back the per-sample losses of the batch just drawn.
    fn update(&mut self, timesteps: &[i64], losses: &[f32], progress: TrainProgress) -> Result<()>;
    /// Current distribution π(k) over the training timesteps.
    fn distribution(&self) -> Vec<f32>;
    /// State for checkpoints.
    fn save_state(&self) -> Result<ComponentState>;
    /// Restores [`TimestepSampler::save_state`]'s output.
    fn load_state(&mut self, state: &ComponentState) -> Result<()>;
}

/// Draws which trajectories form a batch and learns from the per-sample losses.
pub trait EpisodeSampler: Send {
    /// Called once with the number of training windows of each episode.
    fn init(&mut self, windows_per_episode: &[usize]) -> Result<()>;
    /// Draws one episode (index into the list given to `init`) per sample.
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<usize>>;
    /// Feeds back the batch just drawn: per sample its episode, the timestep
    /// its loss was computed at and the loss, in the same order (an error
    /// unless all three have one entry per sample).
    fn update(
        &mut self,
        episodes: &[usize],
        timesteps: &[i64],
        losses: &[f32],
        progress: TrainProgress,
    ) -> Result<()>;
    /// Current weight per episode.
    fn weights(&self) -> Vec<f32>;
    /// State for checkpoints.
    fn save_state(&self) -> Result<ComponentState>;
    /// Restores [`EpisodeSampler::save_state`]'s output.
    fn load_state(&mut self, state: &ComponentState) -> Result<()>;
}

/// One chat turn with text and images (provider-neutral).
#[async_trait]
pub trait Vlm: Send + Sync {
    /// Provider and model, for logs (`openai/qwen2-vl-7b-instruct`).
    fn describe(&self) -> String;
    /// Sends one request and returns the reply text.
    async fn chat(&self, request: &VlmRequest) -> Result<VlmReply>;
}

/// Decomposes a task into stages, assigns budgets, and recognises the current stage.
#[async_trait]
pub trait StageOracle: Send + Sync {
    /// Oracle name for logs and schedule tables.
    fn describe(&self) -> String;
    /// Splits the task into stage templates, in task order.
    async fn decompose(&self, task: &TaskContext) -> Result<Vec<StageTemplate>>;
    /// Gives each stage a budget within `ranges`, exactly one stage hardest.
    async fn assign(
        &self,
        task: &TaskContext,
        stages: &[StageTemplate],
        ranges: &BudgetRanges,
    ) -> Result<Vec<StageBudget>>;
    /// Ranks the `top_k` most likely current stages from recent history.
    async fn classify(
        &self,
        stages: &[StageTemplate],
        query: &StageQuery,
        top_k: usize,
    ) -> Result<StageBelief>;
}

/// Chooses the budget of the next chunk. Never blocks the control loop.
pub trait Scheduler: Send {
    /// Starts an episode.
    fn reset(&mut self, seed: u64) -> Result<()>;
    /// Sees every control step's observation (frames included).
    fn observe(&mut self, step: usize, obs: &Observation) -> Result<()>;
    /// The budget of the chunk starting at `step`.
    fn plan(&mut self, step: usize) -> Result<ChunkPlan>;
}

/// A robot or simulator the rollout drives.
pub trait RobotIo: Send {
    /// Dimensions, rate and limits.
    fn spec(&self) -> &RobotSpec;
    /// Starts an episode; the same seed gives the same initial state. The
    /// observation carries the camera image when the robot was configured
    /// with one (`Observation::image`, sized `spec().frame_size`).
    fn reset(&mut self, seed: u64) -> Result<Observation>;
    /// Applies one action (robot units), advances one control period and
    /// returns the observation after it.
    fn act(&mut self, action: &[f32]) -> Result<StepOutcome>;
    /// Brings the robot to a safe, non-moving state. Called on every exit path.
    fn safe_stop(&mut self) -> Result<()>;
}

/// A source of demonstrations.
pub trait Dataset: Send {
    /// Where the data comes from, for logs.
    fn describe(&self) -> String;
    /// Loads every episode.
    fn load(&self) -> Result<EpisodeBuffer>;
    /// One episode as an oracle sees it (frames when the data has them).
    fn demo(&self, buffer: &EpisodeBuffer, episode: usize) -> DemoTrace {
        let r = buffer.episode_range(episode);
        DemoTrace {
            frames: buffer
                .frames
                .as_ref()
                .map(|f| f[r.clone()].to_vec())
                .unwrap_or_default(),
            states: r.clone().map(|t| buffer.state_row(t).to_vec()).collect(),
            actions: r.map(|t| buffer.action_row(t).to_vec()).collect(),
        }
    }
}
