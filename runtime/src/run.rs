//! Composing runs from a config: `vadf train` and `vadf eval`.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vadf_api::{rng::seeded, PluginKind, Result, VadfError};

use crate::checkpoint::{self, Weights};
use crate::eval::EvalSummary;
use crate::policy::Policy;
use crate::rollout::{run_episode, EpisodeRecord};
use crate::trainer::{self, RunSpec, TrainOptions, TrainParts, TrainSummary};
use crate::Composition;

/// `[eval]`: how a checkpoint is evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalOptions {
    /// Episodes per variant.
    pub episodes: usize,
    /// Reset seed of the first episode (then +1 each); keep it outside the
    /// demonstrations' seeds (Push-T uses 100000).
    pub first_seed: u64,
    /// Step limit per episode (default: the robot's).
    pub max_steps: Option<usize>,
    /// Which weights to evaluate.
    pub weights: Weights,
    /// Episodes run in parallel, each worker with its own robot, scheduler
    /// and policy (results do not depend on it: every episode is seeded by its
    /// reset seed). With more than one, libtorch runs one thread per worker,
    /// so latencies stay single-thread figures. Only for robots that can be
    /// built several times (simulators); a physical arm needs 1.
    pub workers: usize,
    /// The configurations compared; the first is the speedup baseline.
    /// Empty: one variant from the top-level `[noise]` and `[scheduler]`.
    pub variants: Vec<EvalVariant>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            episodes: 50,
            first_seed: 100_000,
            max_steps: None,
            weights: Weights::Ema,
            workers: 1,
            variants: Vec::new(),
        }
    }
}

/// One evaluated configuration: a noise scheduler and a budget scheduler.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalVariant {
    /// Row label in the report.
    pub label: String,
    /// `NoiseScheduler` table (default: the top-level `[noise]`).
    #[serde(default)]
    pub noise: Option<toml::Table>,
    /// `Scheduler` table (default: the top-level `[scheduler]`).
    #[serde(default)]
    pub scheduler: Option<toml::Table>,
}

/// A variant's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VariantResult {
    /// Aggregates.
    pub summary: EvalSummary,
    /// Every episode.
    pub episodes: Vec<EpisodeRecord>,
}

fn parse_section<T: serde::de::DeserializeOwned + Default>(
    comp: &Composition,
    key: &str,
) -> Result<T> {
    match comp.table(key) {
        None => Ok(T::default()),
        Some(t) => serde_path_to_error::deserialize(toml::Value::Table(t.clone())).map_err(|e| {
            VadfError::Config {
                file: comp.file.clone(),
                key: format!("{key}.{}", e.path()),
                message: e.into_inner().to_string(),
            }
        }),
    }
}

/// The `[train]` options; the run seed applies unless `[train] seed` is set.
pub fn train_options(comp: &Composition) -> Result<TrainOptions> {
    let mut opts: TrainOptions = parse_section(comp, "train")?;
    if !comp.table("train").is_some_and(|t| t.contains_key("seed")) {
        opts.seed = comp.config.seed;
    }
    opts.validate().map_err(|e| VadfError::Config {
        file: comp.file.clone(),
        key: "train".into(),
        message: e.to_string(),
    })?;
    Ok(opts)
}

/// The `[eval]` options, each variant's tables checked.
pub fn eval_options(comp: &Composition) -> Result<EvalOptions> {
    let opts: EvalOptions = parse_section(comp, "eval")?;
    if opts.episodes == 0 {
        return Err(VadfError::Config {
            file: comp.file.clone(),
            key: "eval.episodes".into(),
            message: "0 is out of range; valid: 1 ..".into(),
        });
    }
    if opts.workers == 0 || opts.workers > 64 {
        return Err(VadfError::Config {
            file: comp.file.clone(),
            key: "eval.workers".into(),
            message: format!("{} is out of range; valid: 1 ..= 64", opts.workers),
        });
    }
    for (i, v) in opts.variants.iter().enumerate() {
        let key = format!("eval.variants.{i}");
        if let Some(t) = &v.noise {
            comp.registry.validate(
                &comp.context(&format!("{key}.noise"))?,
                PluginKind::NoiseScheduler,
                t,
            )?;
        }
        if let Some(t) = &v.scheduler {
            let ctx = comp.context(&format!("{key}.scheduler"))?;
            crate::config::check_action_steps(&ctx, t, "")?;
            comp.registry.validate(&ctx, PluginKind::Scheduler, t)?;
        }
    }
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
        toml::from_str(&comp.source).map_err(|e| VadfError::invalid("config", e.to_string()))?;
    let file = std::path::absolute(&comp.file).map_err(|e| VadfError::io(&comp.file, e))?;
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
    toml::to_string(&t).map_err(|e| VadfError::invalid("config", e.to_string()))
}

/// Trains the config's backbone on its dataset; writes into `run_dir`.
pub fn train(comp: &Composition, run_dir: &Path, resume: Option<PathBuf>) -> Result<TrainSummary> {
    let (parts, opts) = train_parts(comp)?;
    let run = RunSpec {
        run_dir: run_dir.to_path_buf(),
        config_toml: resolved_config(comp)?,
        resume,
    };
    let (summary, _) = trainer::train(parts, opts, run)?;
    Ok(summary)
}

/// Builds what [`train`] trains (dataset loaded and checked against the
/// policy dims, backbone, noise scheduler, both samplers) and the `[train]`
/// options, without training: for callers that wrap a component first
/// (e.g. `vadf bench aln` times the samplers).
pub fn train_parts(comp: &Composition) -> Result<(TrainParts, TrainOptions)> {
    comp.validate()?;
    let opts = train_options(comp)?;
    let dataset_ctx = comp.context("dataset")?;
    let dataset = comp
        .registry
        .build_dataset(&dataset_ctx, comp.require("dataset", "training")?)?;
    let data = dataset.load()?;
    data.validate()?;
    let p = &comp.config.policy;
    if data.state_dim != p.state_dim || data.action_dim != p.action_dim {
        return Err(VadfError::Config {
            file: comp.file.clone(),
            key: "policy".into(),
            message: format!(
                "the dataset ({}) has state_dim {} and action_dim {}, the policy says {} and {}",
                dataset.describe(),
                data.state_dim,
                data.action_dim,
                p.state_dim,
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

/// Evaluates a checkpoint with every variant of the config's `[eval]`,
/// the robot of the config. Progress goes to `on_episode`.
pub fn evaluate(
    comp: &Composition,
    checkpoint: &Path,
    mut on_episode: impl FnMut(&str, &EpisodeRecord) + Send,
) -> Result<Vec<VariantResult>> {
    let opts = eval_options(comp)?;
    let ckpt_text = checkpoint::read_config(checkpoint)?;
    let ckpt_comp = Composition::from_str(&checkpoint.join(checkpoint::files::CONFIG), &ckpt_text)?;
    let variants = if opts.variants.is_empty() {
        vec![EvalVariant {
            label: "default".into(),
            noise: None,
            scheduler: None,
        }]
    } else {
        opts.variants.clone()
    };
    let workers = opts.workers.min(opts.episodes);
    let mut robots = (0..workers)
        .map(|_| {
            comp.registry.build_robot(
                &comp.context("robot")?,
                comp.require("robot", "evaluation")?,
            )
        })
        .collect::<Result<Vec<_>>>()?;
    let threads = (workers > 1).then(|| {
        let before = tch::get_num_threads();
        tch::set_num_threads(1);
        before
    });
    let on_episode = std::sync::Mutex::new(&mut on_episode);
    let mut results: Vec<VariantResult> = Vec::new();
    for (i, v) in variants.iter().enumerate() {
        let key = if opts.variants.is_empty() {
            String::new()
        } else {
            format!("eval.variants.{i}.")
        };
        let noise_t = v
            .noise
            .clone()
            .map(Ok)
            .unwrap_or_else(|| comp.require("noise", "evaluation").cloned())?;
        let sched_t = v
            .scheduler
            .clone()
            .map(Ok)
            .unwrap_or_else(|| comp.require("scheduler", "evaluation").cloned())?;
        // Worker `w` runs episodes w, w + workers, ...; each builds its own
        // scheduler and policy.
        let run_worker = |w: usize,
                          robot: &mut Box<dyn vadf_api::RobotIo>|
         -> Result<Vec<EpisodeRecord>> {
            let noise = comp
                .registry
                .build_noise_scheduler(&comp.context(&format!("{key}noise"))?, &noise_t)?;
            let mut scheduler = comp
                .registry
                .build_scheduler(&comp.context(&format!("{key}scheduler"))?, &sched_t)?;
            let denoiser = ckpt_comp.registry.build_denoiser(
                &ckpt_comp.context("backbone")?,
                ckpt_comp.require("backbone", "the checkpoint")?,
            )?;
            let mut policy = Policy::from_checkpoint(
                checkpoint,
                denoiser,
                noise,
                opts.weights,
                Some(&comp.config.policy),
                comp.device()?,
                comp.config.seed,
            )?;
            let mut out = Vec::new();
            for e in (w..opts.episodes).step_by(workers) {
                let seed = opts.first_seed + e as u64;
                policy.rng = seeded(comp.config.seed ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                let rec = run_episode(
                    robot.as_mut(),
                    &mut policy,
                    scheduler.as_mut(),
                    seed,
                    opts.max_steps,
                )?;
                (on_episode.lock().unwrap_or_else(|p| p.into_inner()))(&v.label, &rec);
                out.push(rec);
            }
            Ok(out)
        };
        let per_worker: Vec<Result<Vec<EpisodeRecord>>> = if workers == 1 {
            vec![run_worker(0, &mut robots[0])]
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = robots
                    .iter_mut()
                    .enumerate()
                    .map(|(w, robot)| s.spawn(move || run_worker(w, robot)))
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join().unwrap_or_else(|_| {
                            Err(VadfError::invalid(
                                "evaluation",
                                "an evaluation worker panicked",
                            ))
                        })
                    })
                    .collect()
            })
        };
        let mut by_worker = Vec::with_capacity(workers);
        for r in per_worker {
            match r {
                Ok(eps) => by_worker.push(eps.into_iter()),
                Err(e) => {
                    if let Some(n) = threads {
                        tch::set_num_threads(n);
                    }
                    return Err(e);
                }
            }
        }
        // Back into seed order: episode e came from worker e % workers.
        let episodes: Vec<EpisodeRecord> = (0..opts.episodes)
            .filter_map(|e| by_worker[e % workers].next())
            .collect();
        let mut summary = EvalSummary::from_episodes(v.label.clone(), &episodes);
        if let Some(base) = results.first() {
            summary.compare_to(&base.summary);
        }
        results.push(VariantResult { summary, episodes });
    }
    if let Some(n) = threads {
        tch::set_num_threads(n);
    }
    if let Some(first) = results.first_mut() {
        let base = first.summary.clone();
        first.summary.compare_to(&base);
    }
    Ok(results)
}
