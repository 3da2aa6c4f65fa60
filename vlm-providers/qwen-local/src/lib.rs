//! # vadf-qwen-local
//!
//! A [`Vlm`](vadf_api::Vlm) that runs Qwen2-VL or Qwen2.5-VL **in-process**
//! from a Hugging Face model directory on disk (plugin `qwen-local`),
//! through [mistral.rs](https://github.com/EricLBuehler/mistral.rs) 0.8.1
//! (pinned: its builder API changes between releases). No server, no
//! network: the directory is read as it is (`config.json`, `tokenizer.json`,
//! `tokenizer_config.json` or a chat template file, `preprocessor_config.json`,
//! `*.safetensors` shards).
//!
//! The inference engine is the cargo feature `engine` (the root package's
//! `qwen-local` feature turns it on; `cuda` adds CUDA kernels). Without it
//! this crate builds only what needs no engine (the config, the model
//! directory checks, the prompt and image preparation) and registers no
//! plugin, so the default workspace build stays lean. The engine needs
//! mistral.rs 0.8.1 with `patches/mistralrs-core-0.8.1.patch` (Qwen2-VL
//! decoding fixes); `scripts/qwen-engine.sh` applies it and runs cargo.
//!
//! Defaults are the paper's: images fitted and centre-padded to 448×448 and
//! held to Qwen2-VL's pixel bounds (the same preprocessing as the HTTP
//! providers, [`vadf_vlm_common::preprocess`]); decoding comes with each request
//! (temperature 0.1, top-p 0.7, 1024 tokens unless the oracle's config says
//! otherwise). The model is loaded once per process: every `qwen-local`
//! built with the same directory and options shares one engine, so
//! decomposition, assignment and online classification use one copy.
#![warn(missing_docs)]

use std::path::PathBuf;

use serde::Deserialize;
use vadf_api::{BuildContext, Result, VadfError};
use vadf_vlm_common::ImageOptions;

pub mod model_dir;
pub mod prompt;

#[cfg(feature = "engine")]
mod engine;
#[cfg(feature = "engine")]
pub use engine::{load_shared, QwenLocalVlm, SharedEngine};

pub use model_dir::{Arch, ModelDir};

/// Errors of the `qwen-local` provider.
#[derive(Debug, thiserror::Error)]
pub enum QwenLocalError {
    /// The model directory is missing or not a directory.
    #[error("model directory {dir}: {problem}")]
    ModelDir {
        /// The directory.
        dir: PathBuf,
        /// What is wrong and how to fix it.
        problem: String,
    },
    /// A file the model needs is not in the directory.
    #[error("model directory {dir} is incomplete: {file} ({what}) is missing; download the complete model folder (all of config.json, tokenizer.json, tokenizer_config.json, preprocessor_config.json, the *.safetensors shards)")]
    MissingFile {
        /// The directory.
        dir: PathBuf,
        /// The missing file (or the alternatives).
        file: String,
        /// What it is for.
        what: String,
    },
    /// Shards named by `model.safetensors.index.json` are missing.
    #[error("model directory {dir} is incomplete: {} of {total} weight shards named in model.safetensors.index.json are missing: {}; finish the download", .missing.len(), .missing.join(", "))]
    MissingShards {
        /// The directory.
        dir: PathBuf,
        /// The missing shard files.
        missing: Vec<String>,
        /// Shards the index names.
        total: usize,
    },
    /// A file exists but cannot be used.
    #[error("{path} {problem}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// `config.json` names an architecture this provider does not load.
    #[error("{config}: architectures = {architectures:?}, model_type = {model_type:?} is not supported by qwen-local; supported: Qwen2VLForConditionalGeneration (qwen2_vl), Qwen2_5_VLForConditionalGeneration (qwen2_5_vl)")]
    UnsupportedArch {
        /// The config file.
        config: PathBuf,
        /// `architectures` as found.
        architectures: Vec<String>,
        /// `model_type` as found.
        model_type: Option<String>,
    },
    /// Not enough memory to load the model.
    #[error("out of memory loading {dir} on {device}: {detail}; use a quantised load (`isq = \"Q4K\"` needs about a third of the bf16 size), a smaller model, or a machine with more memory")]
    OutOfMemory {
        /// The model directory.
        dir: PathBuf,
        /// `cpu` or `cuda`.
        device: String,
        /// What was needed / what the engine said.
        detail: String,
    },
    /// The engine failed to load the model.
    #[error("loading {dir}: {message}")]
    Load {
        /// The model directory.
        dir: PathBuf,
        /// The engine's message.
        message: String,
    },
    /// Generation failed.
    #[error("generation: {0}")]
    Inference(String),
    /// An image could not be prepared (the message says which and why).
    #[error("{0}")]
    Image(String),
    /// The request cannot be run as it is.
    #[error("request: {0}")]
    Request(String),
}

impl From<QwenLocalError> for VadfError {
    fn from(e: QwenLocalError) -> Self {
        VadfError::plugin("vadf-qwen-local", e)
    }
}

/// Where the model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when built with the `cuda` feature and a GPU is present, else CPU.
    #[default]
    Auto,
    /// CPU.
    Cpu,
    /// CUDA (needs the `cuda` feature).
    Cuda,
}

/// The dtype weights are loaded and computed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DTypeChoice {
    /// mistral.rs's choice for the device (bf16 where supported).
    #[default]
    Auto,
    /// bfloat16.
    Bf16,
    /// float16.
    F16,
    /// float32.
    F32,
}

/// In-situ quantisation types mistral.rs applies at load (GGML k-quants,
/// HQQ, FP8); passed through as named.
pub const ISQ_TYPES: [&str; 15] = [
    "Q4_0", "Q4_1", "Q5_0", "Q5_1", "Q8_0", "Q8_1", "Q2K", "Q3K", "Q4K", "Q5K", "Q6K", "Q8K",
    "HQQ4", "HQQ8", "F8E4M3",
];

/// Config of the `qwen-local` plugin.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QwenLocalParams {
    /// The Hugging Face model directory (relative paths: to the config file).
    pub model_dir: PathBuf,
    /// Override the architecture detected from `config.json`
    /// (`qwen2_vl` / `qwen2_5_vl`).
    #[serde(default)]
    pub arch: Option<String>,
    /// `auto` (default), `cpu` or `cuda`.
    #[serde(default)]
    pub device: DeviceChoice,
    /// `auto` (default), `bf16`, `f16` or `f32`.
    #[serde(default)]
    pub dtype: DTypeChoice,
    /// In-situ quantisation at load, one of [`ISQ_TYPES`] (e.g. `Q4K`).
    #[serde(default)]
    pub isq: Option<String>,
    /// Most images per request; more are thinned uniformly (first and last
    /// kept), with a warning. Each 448×448 image is 256 tokens.
    #[serde(default)]
    pub max_images: Option<usize>,
    /// Image preprocessing (paper: 448×448 centre pad).
    #[serde(default)]
    pub image: ImageOptions,
    /// Skip the free-memory check before loading on CPU.
    #[serde(default)]
    pub skip_memory_check: bool,
}

impl QwenLocalParams {
    /// The architecture override, parsed.
    pub fn arch_override(&self) -> std::result::Result<Option<Arch>, String> {
        match &self.arch {
            None => Ok(None),
            Some(s) => Arch::parse(s).map(Some).ok_or_else(|| {
                format!("`{s}` is not supported; valid: qwen2_vl, qwen2_5_vl (or leave it out to read config.json)")
            }),
        }
    }
}

/// Parses and checks a `qwen-local` table; returns the params with
/// `model_dir` resolved against the config file, and what the directory
/// holds. Reads only small JSON files (no weights).
pub fn check(ctx: &BuildContext, table: &toml::Table) -> Result<(QwenLocalParams, ModelDir)> {
    let mut p: QwenLocalParams = ctx.parse(table)?;
    p.model_dir = ctx.resolve_path(&p.model_dir);
    let arch = p.arch_override().map_err(|m| ctx.config_error("arch", m))?;
    if let Some(q) = &p.isq {
        if !ISQ_TYPES.iter().any(|t| t.eq_ignore_ascii_case(q)) {
            return Err(ctx.config_error(
                "isq",
                format!(
                    "`{q}` is not an in-situ quantisation type; valid: {}",
                    ISQ_TYPES.join(", ")
                ),
            ));
        }
    }
    if p.device == DeviceChoice::Cuda && !cfg!(feature = "cuda") {
        return Err(ctx.config_error(
            "device",
            "`cuda` needs a build with the `cuda` feature (scripts/qwen-engine.sh build --release --features qwen-local,vadf-qwen-local/cuda); use `auto` or `cpu`",
        ));
    }
    vadf_vlm_common::check_images(ctx, p.max_images, 64, &p.image)?;
    let dir = model_dir::inspect(&p.model_dir, arch)
        .map_err(|e| ctx.config_error("model_dir", e.to_string()))?;
    Ok((p, dir))
}

#[cfg(feature = "engine")]
fn validate(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    check(ctx, table).map(|_| ())
}

#[cfg(feature = "engine")]
fn build(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn vadf_api::Vlm>> {
    let (params, dir) = check(ctx, table)?;
    Ok(Box::new(QwenLocalVlm::load(params, dir)?))
}

#[cfg(feature = "engine")]
vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "qwen-local",
        description: "Qwen2-VL / Qwen2.5-VL in-process from a local Hugging Face model directory (mistral.rs)",
        validate,
        build: vadf_api::Constructor::Vlm(build),
    }
}
