//! Core types the traits exchange.
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::{Result, VadfError};

/// How much compute the next action chunk gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Budget {
    /// Actions of the chunk executed before re-planning (N_a).
    pub n_action_steps: usize,
    /// Denoising steps used to produce the chunk (N_d).
    pub n_denoise_steps: usize,
}

/// The allowed ranges of a [`Budget`] (inclusive), as HVTS assigns them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BudgetRanges {
    /// `[min, max]` executed action steps; the paper uses `[8, 16]`.
    pub n_action_steps: [usize; 2],
    /// `[min, max]` denoising steps; the paper uses `[20, 40]`.
    pub n_denoise_steps: [usize; 2],
}

impl Default for BudgetRanges {
    fn default() -> Self {
        BudgetRanges {
            n_action_steps: [8, 16],
            n_denoise_steps: [20, 40],
        }
    }
}

impl BudgetRanges {
    /// The safe budget: most denoising, shortest execution.
    pub fn safe(&self) -> Budget {
        Budget {
            n_action_steps: self.n_action_steps[0],
            n_denoise_steps: self.n_denoise_steps[1],
        }
    }

    /// Whether `b` lies inside both ranges.
    pub fn contains(&self, b: Budget) -> bool {
        (self.n_action_steps[0]..=self.n_action_steps[1]).contains(&b.n_action_steps)
            && (self.n_denoise_steps[0]..=self.n_denoise_steps[1]).contains(&b.n_denoise_steps)
    }
}

/// Shapes of the policy: what goes in and what comes out of the denoiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyDims {
    /// Low-dimensional observation size per step.
    pub state_dim: usize,
    /// Action size per step.
    pub action_dim: usize,
    /// Length of a predicted action chunk.
    pub horizon: usize,
    /// Observation steps the policy conditions on.
    pub n_obs_steps: usize,
    /// Default executed action steps (vanilla DP).
    pub n_action_steps: usize,
    /// `[height, width]` of image observations, when the policy uses images.
    #[serde(default)]
    pub image_size: Option<[u32; 2]>,
    /// Points per cloud, when the policy uses point clouds.
    #[serde(default)]
    pub n_points: Option<usize>,
    /// Which entries of the source's state (the robot's observation, the
    /// dataset's rows) the policy sees, e.g. only the agent's own for an
    /// image policy as DP's `agent_pos`; none: the whole row, of `state_dim`
    /// entries. Its length is `state_dim`. The stage oracles see the whole row.
    #[serde(default)]
    pub state_indices: Option<Vec<usize>>,
}

impl PolicyDims {
    /// Largest executable chunk: actions run from index `n_obs_steps - 1` to the horizon's end.
    pub fn max_action_steps(&self) -> usize {
        self.horizon + 1 - self.n_obs_steps
    }

    /// Whether a source whose state rows have `width` entries can feed the
    /// policy: every `state_indices` entry inside, or exactly `state_dim`.
    pub fn takes_source_state(&self, width: usize) -> bool {
        match &self.state_indices {
            Some(ix) => ix.iter().all(|&i| i < width),
            None => width == self.state_dim,
        }
    }

    /// What the policy needs of a source's state rows, for messages.
    pub fn source_state_needs(&self) -> String {
        match &self.state_indices {
            Some(ix) => format!(
                "more than {} entries (policy.state_indices)",
                ix.iter().max().copied().unwrap_or(0)
            ),
            None => format!("[{}] (policy.state_dim)", self.state_dim),
        }
    }

    /// Appends the policy's state out of a source row to `out` (the row is
    /// assumed checked with [`PolicyDims::takes_source_state`]).
    pub fn push_policy_state(&self, row: &[f32], out: &mut Vec<f32>) {
        match &self.state_indices {
            Some(ix) => out.extend(ix.iter().map(|&i| row[i])),
            None => out.extend_from_slice(row),
        }
    }
}

/// An RGB8 image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RgbFrame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub data: Vec<u8>,
}

impl RgbFrame {
    /// Builds a frame, checking the buffer length.
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self> {
        let want = width as usize * height as usize * 3;
        if data.len() != want {
            return Err(VadfError::shape(
                "rgb frame",
                format!("{want} bytes ({width}x{height}x3)"),
                format!("{} bytes", data.len()),
            ));
        }
        Ok(RgbFrame {
            width,
            height,
            data,
        })
    }
}

/// A point cloud in the robot's frame, metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct PointCloud {
    /// xyz per point.
    pub points: Vec<[f32; 3]>,
}

/// One observation from a robot or a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Observation {
    /// Low-dimensional state (proprioception, keypoints...).
    pub state: Vec<f32>,
    /// Camera image, when the robot has one.
    #[serde(default)]
    pub image: Option<RgbFrame>,
    /// Point cloud, when the robot has one.
    #[serde(default)]
    pub points: Option<PointCloud>,
}

/// A batch of observation windows as tensors, already normalised.
#[derive(Debug)]
pub struct ObsBatch {
    /// `[B, n_obs_steps, state_dim]` float.
    pub state: Tensor,
    /// `[B, n_obs_steps, 3, H, W]` float in `[0, 1]`, when images are used.
    pub image: Option<Tensor>,
    /// `[B, n_obs_steps, N, 3]` float, when point clouds are used.
    pub points: Option<Tensor>,
}

impl ObsBatch {
    /// Batch size.
    pub fn batch_size(&self) -> i64 {
        self.state.size()[0]
    }
}

/// An action chunk predicted by the policy, in robot units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// `horizon` rows of `action_dim` values.
    pub actions: Vec<Vec<f32>>,
    /// The budget the chunk was made with.
    pub budget: Budget,
}

/// What a robot tells the policy and the rollout loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotSpec {
    /// Human-readable robot or task name.
    pub name: String,
    /// Observation state size.
    pub state_dim: usize,
    /// Action size.
    pub action_dim: usize,
    /// Control rate in Hz.
    pub control_hz: f64,
    /// Per-dimension lower action limit.
    pub action_low: Vec<f32>,
    /// Per-dimension upper action limit.
    pub action_high: Vec<f32>,
    /// Step limit of one episode.
    pub max_steps: usize,
    /// `[height, width]` of frames, when the robot renders or has a camera.
    pub frame_size: Option<[u32; 2]>,
    /// True for hardware that one controller at a time may move (a real arm,
    /// or a stand-in for one): it is never built twice, e.g. for parallel
    /// evaluation workers. False for simulators.
    pub physical: bool,
}

/// The result of one `RobotIo::act`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepOutcome {
    /// Observation after the action.
    pub observation: Observation,
    /// Task reward (partial progress), in `[0, 1]` for the built-in tasks.
    pub reward: f32,
    /// The episode is over (success, failure or step limit).
    pub done: bool,
    /// The task was achieved.
    pub success: bool,
    /// Ground-truth stage index, for evaluation and tests only: never shown to an oracle.
    pub true_stage: Option<usize>,
}

/// One semantic stage of a task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTemplate {
    /// Identifier, words joined by underscores (`grasp_object`).
    pub name: String,
    /// What happens in this stage.
    pub description: String,
    /// What the oracle that made the stage recognises it by (the trajectory
    /// oracle's stage prototype); `None` for VLM oracles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signature: Option<OracleData>,
}

/// Data a stage oracle keeps with a stage for itself: opaque text (e.g. JSON)
/// that only the oracle that made it decodes; a schedule table stores it as a
/// string.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct OracleData(String);

impl OracleData {
    /// Wraps an oracle's encoded data.
    pub fn new(text: impl Into<String>) -> Self {
        OracleData(text.into())
    }

    /// The encoded text, for the oracle that made it.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

/// A stage with its budget, as stored in a schedule table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageBudget {
    /// Stage name (matches a [`StageTemplate`]).
    pub name: String,
    /// Executed action steps in this stage.
    pub n_action_steps: usize,
    /// Denoising steps in this stage.
    pub n_denoise_steps: usize,
}

impl StageBudget {
    /// The budget as a [`Budget`].
    pub fn budget(&self) -> Budget {
        Budget {
            n_action_steps: self.n_action_steps,
            n_denoise_steps: self.n_denoise_steps,
        }
    }
}

/// Ranked stage probabilities from one classification, best first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct StageBelief {
    /// `(stage name, probability)`, sorted by probability, descending.
    pub ranked: Vec<(String, f32)>,
}

/// The offline HVTS plan of one task: stages and their budgets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleTable {
    /// Task text the table was made for.
    pub task: String,
    /// Oracle that made it (`vlm/openai`, `trajectory`...).
    pub oracle: String,
    /// The ranges budgets were assigned within.
    pub ranges: BudgetRanges,
    /// Stage templates in task order.
    pub stages: Vec<StageTemplate>,
    /// One budget per stage, same order.
    pub budgets: Vec<StageBudget>,
}

impl ScheduleTable {
    /// Index of a stage by name.
    pub fn stage_index(&self, name: &str) -> Option<usize> {
        self.stages.iter().position(|s| s.name == name)
    }
}

/// One demonstration as an oracle sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct DemoTrace {
    /// Frames of the demo (may be empty for VLM-free oracles).
    pub frames: Vec<RgbFrame>,
    /// State per step.
    pub states: Vec<Vec<f32>>,
    /// Action per step.
    pub actions: Vec<Vec<f32>>,
}

/// What an oracle is told about the task to plan.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TaskContext {
    /// Task instruction, e.g. "pick up the cube and place it in the bin".
    pub task: String,
    /// Number of stages wanted (K).
    pub n_stages: usize,
    /// One or more expert demonstrations.
    pub demos: Vec<DemoTrace>,
}

/// The recent history an oracle classifies, oldest first.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StageQuery {
    /// Recent frames, oldest first.
    pub frames: Vec<RgbFrame>,
    /// Recent states, oldest first.
    pub states: Vec<Vec<f32>>,
    /// Control step of the newest entry.
    pub step: usize,
    /// Index of the stage currently believed, if any.
    pub current_stage: Option<usize>,
}

/// What a scheduler decided for the next chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkPlan {
    /// The budget to use.
    pub budget: Budget,
    /// The stage believed current, if the scheduler tracks stages.
    pub stage: Option<String>,
    /// Why this budget (fallback, late oracle...), when not the normal path.
    pub note: Option<String>,
}

/// Whether the model predicts the noise or the clean sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// ε prediction (Diffusion Policy's default).
    #[default]
    Epsilon,
    /// x₀ prediction (DP3).
    Sample,
}

/// Progress of a training run, passed to samplers that anneal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrainProgress {
    /// Optimiser steps done before this one.
    pub step: usize,
    /// Planned total steps.
    pub total_steps: usize,
}

/// Saved state of a stateful component (sampler, optimiser), for checkpoints.
#[derive(Debug, Default)]
pub struct ComponentState {
    /// Small structured state.
    pub json: serde_json::Value,
    /// Named tensors (network weights and the like).
    pub tensors: Vec<(String, Tensor)>,
}

/// Token accounting of one VLM call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct TokenUsage {
    /// Prompt tokens.
    pub prompt_tokens: u64,
    /// Generated tokens.
    pub completion_tokens: u64,
}

/// One part of a VLM message.
#[derive(Debug, Clone, PartialEq)]
pub enum ContentPart {
    /// Plain text.
    Text(String),
    /// An image; providers apply their preprocessing.
    Image(RgbFrame),
}

/// Decoding parameters; defaults are the paper's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Decoding {
    /// Sampling temperature (paper: 0.1).
    pub temperature: f32,
    /// Nucleus sampling mass (paper: 0.7).
    pub top_p: f32,
    /// Generation limit (paper: 1024).
    pub max_tokens: u32,
    /// Sampling seed, where the server honours one.
    #[serde(default)]
    pub seed: Option<u64>,
}

impl Default for Decoding {
    fn default() -> Self {
        Decoding {
            temperature: 0.1,
            top_p: 0.7,
            max_tokens: 1024,
            seed: None,
        }
    }
}

/// One chat turn to a VLM.
#[derive(Debug, Clone, PartialEq)]
pub struct VlmRequest {
    /// System prompt, if any.
    pub system: Option<String>,
    /// User message parts in order (images and text interleaved).
    pub parts: Vec<ContentPart>,
    /// Decoding parameters.
    pub decoding: Decoding,
}

/// A VLM's answer.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VlmReply {
    /// The generated text.
    pub text: String,
    /// Token accounting, if the provider reports it.
    pub usage: Option<TokenUsage>,
}
