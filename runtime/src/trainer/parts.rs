//! What a training run is made of: its components and where it writes.
use std::path::PathBuf;

use tch::Device;
use vadf_api::{
    Denoiser, EpisodeBuffer, EpisodeSampler, NoiseScheduler, PolicyDims, TimestepSampler,
};

/// The components a run trains.
pub struct TrainParts {
    /// The backbone.
    pub denoiser: Box<dyn Denoiser>,
    /// The noise scheduler.
    pub noise: Box<dyn NoiseScheduler>,
    /// Draws k (ALN or not).
    pub timestep_sampler: Box<dyn TimestepSampler>,
    /// Draws episodes (ALN re-weighting or not).
    pub episode_sampler: Box<dyn EpisodeSampler>,
    /// The demonstrations.
    pub data: EpisodeBuffer,
    /// Policy shapes.
    pub dims: PolicyDims,
    /// Device of the denoiser.
    pub device: Device,
}

/// The names a run writes into its run directory.
pub mod outputs {
    /// One JSON line per logged step.
    pub const METRICS: &str = "metrics.jsonl";
    /// The run summary.
    pub const SUMMARY: &str = "summary.json";
    /// The checkpoint directories (`step_*`, `last`).
    pub const CHECKPOINTS: &str = "checkpoints";
    /// All of them.
    pub const ALL: [&str; 3] = [METRICS, SUMMARY, CHECKPOINTS];
}

/// Where a run writes and what it continues from.
#[derive(Debug, Clone, Default)]
pub struct RunSpec {
    /// Run directory: `metrics.jsonl`, `summary.json`, `checkpoints/`.
    pub run_dir: PathBuf,
    /// The resolved run config (TOML text), stored in every checkpoint.
    pub config_toml: String,
    /// Continue from this checkpoint directory.
    pub resume: Option<PathBuf>,
}
