//! Composing a training run from a config: the `[train]` options, the parts
//! the trainer trains, the config stored in checkpoints, and `vadf train`.
use std::path::{Path, PathBuf};

use crate::config::Composition;
use crate::error::{Result, RuntimeError};
use crate::trainer::{self, RunSpec, TrainOptions, TrainParts, TrainSummary};

/// The `[train]` options; the run seed applies unless `[train] seed` is set.
pub fn train_options(comp: &Composition) -> Result<TrainOptions> {
    let mut opts: TrainOptions = comp.section("train")?;
    if !comp.table("train").is_some_and(|t| t.contains_key("seed")) {
        opts.seed = comp.config.seed;
    }
    opts.validate().map_err(|e| RuntimeError::Config {
        file: comp.file.clone(),
        key: "train".into(),
        message: e.to_string(),
    })?;
    Ok(opts)
}

fn table_or_default(comp: &Composition, key: &str, default_kind: &str) -> toml::Table {
    comp.table(key).cloned().unwrap_or_else(|| {
        let mut t = toml::Table::new();
        t.insert("kind".into(), toml::Value::String(default_kind.into()));
        t
    })
}

/// The config as stored in checkpoints: the source file recorded (relative
/// paths keep resolving against its folder) and plugin paths made absolute.
pub fn resolved_config(comp: &Composition) -> Result<String> {
    let mut t: toml::Table =
        toml::from_str(&comp.source).map_err(|e| RuntimeError::invalid("config", e.to_string()))?;
    let file = std::path::absolute(&comp.file).map_err(|e| RuntimeError::io(&comp.file, e))?;
    if !t.contains_key("source_file") {
        t.insert(
            "source_file".into(),
            toml::Value::String(file.display().to_string()),
        );
    }
    if let Some(toml::Value::Table(p)) = t.get_mut("plugins") {
        if let Some(toml::Value::Array(libs)) = p.get_mut("load") {
            for lib in libs.iter_mut() {
                if let Some(s) = lib.as_str() {
                    let abs = file.parent().unwrap_or(Path::new("/")).join(s);
                    *lib = toml::Value::String(abs.display().to_string());
                }
            }
        }
    }
    toml::to_string(&t).map_err(|e| RuntimeError::invalid("config", e.to_string()))
}

/// Trains the config's backbone on its dataset; writes into `run_dir`.
pub fn train(comp: &Composition, run_dir: &Path, resume: Option<PathBuf>) -> Result<TrainSummary> {
    let (parts, opts) = train_parts(comp)?;
    let run = RunSpec {
        run_dir: run_dir.to_path_buf(),
        config_toml: resolved_config(comp)?,
        resume,
    };
    let group = group_from_env(&opts)?;
    let (summary, _) = trainer::train_in(parts, opts, run, group)?;
    Ok(summary)
}

/// This process's rank and the world size from torchrun's variables
/// (`(0, 1)` when not launched by it): only rank 0 writes a run's files.
pub fn launcher_rank() -> Result<(usize, usize)> {
    Ok(vadf_dist::Rendezvous::from_env(std::time::Duration::ZERO)?
        .map_or((0, 1), |r| (r.rank, r.world_size)))
}

/// The data-parallel group torchrun's variables describe (`WORLD_SIZE` > 1),
/// joined with `train.dist_timeout_s`; none for a single process.
pub fn group_from_env(opts: &TrainOptions) -> Result<Option<vadf_dist::ProcessGroup>> {
    let timeout = std::time::Duration::from_secs_f64(opts.dist_timeout_s);
    match vadf_dist::Rendezvous::from_env(timeout)? {
        Some(r) if r.world_size > 1 => Ok(Some(vadf_dist::ProcessGroup::new(&r)?)),
        _ => Ok(None),
    }
}

/// Builds what [`train`] trains (dataset loaded and checked against the
/// policy dims, backbone, noise scheduler, both samplers) and the `[train]`
/// options, without training: for callers that wrap a component first
/// (e.g. `vadf bench aln` times the samplers).
pub fn train_parts(comp: &Composition) -> Result<(TrainParts, TrainOptions)> {
    comp.validate()?;
    let dataset_ctx = comp.context("dataset")?;
    let dataset = comp
        .registry
        .build_dataset(&dataset_ctx, comp.require("dataset", "training")?)?;
    let data = dataset.load()?;
    train_parts_on(comp, data, &dataset.describe())
}

/// [`train_parts`] on demonstrations already loaded (`what`: where they came
/// from, for errors); the config's `[dataset]` is not used.
pub fn train_parts_on(
    comp: &Composition,
    data: vadf_api::EpisodeBuffer,
    what: &str,
) -> Result<(TrainParts, TrainOptions)> {
    let opts = train_options(comp)?;
    data.validate()?;
    let p = &comp.config.policy;
    if !p.takes_source_state(data.state_dim) || data.action_dim != p.action_dim {
        return Err(RuntimeError::Config {
            file: comp.file.clone(),
            key: "policy".into(),
            message: format!(
                "the dataset ({what}) has state_dim {} and action_dim {}; the policy needs a state of {} and {} actions",
                data.state_dim,
                data.action_dim,
                p.source_state_needs(),
                p.action_dim
            ),
        });
    }
    let denoiser = comp.registry.build_denoiser(
        &comp.context("backbone")?,
        comp.require("backbone", "training")?,
    )?;
    let noise = comp
        .registry
        .build_noise_scheduler(&comp.context("noise")?, comp.require("noise", "training")?)?;
    // Without a [train.timestep_sampler], uniform over the noise scheduler's K.
    let mut ts_table = table_or_default(comp, "train.timestep_sampler", "uniform");
    if comp.table("train.timestep_sampler").is_none() {
        ts_table.insert(
            "num_train_timesteps".into(),
            toml::Value::Integer(noise.num_train_timesteps() as i64),
        );
    }
    let ts = comp
        .registry
        .build_timestep_sampler(&comp.context("train.timestep_sampler")?, &ts_table)?;
    let es = comp.registry.build_episode_sampler(
        &comp.context("train.episode_sampler")?,
        &table_or_default(comp, "train.episode_sampler", "uniform"),
    )?;
    let parts = TrainParts {
        denoiser,
        noise,
        timestep_sampler: ts,
        episode_sampler: es,
        data,
        dims: p.clone(),
        device: comp.device()?,
    };
    Ok((parts, opts))
}
