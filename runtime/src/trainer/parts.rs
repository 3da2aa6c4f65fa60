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
