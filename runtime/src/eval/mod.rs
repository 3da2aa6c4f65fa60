//! Evaluating checkpoints: the `[eval]` options and their variants, and
//! episodes run on the config's robot, in parallel workers when it allows.
use std::path::Path;

use serde::{Deserialize, Serialize};
use vadf_api::{rng::seeded, PluginKind, RobotSpec};

use crate::checkpoint::{self, Weights};
use crate::config::Composition;
use crate::error::{Result, RuntimeError};
use crate::policy::{Grouping, Policy};
use crate::rollout::{run_episode, EpisodeRecord};

mod batched;

pub mod interval;
mod summary;

pub use summary::{EvalSummary, MeanStd};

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
    /// built several times (simulators): more than 1 with a physical robot
    /// (`RobotSpec::physical`) is refused.
    pub workers: usize,
    /// Episodes run side by side in one thread, their chunks denoised
    /// together (one batched forward per denoising step), each episode with
    /// its own robot and scheduler and the noise of its own seed: the
    /// records equal those of `batch = 1`, up to the last bits of the
    /// batched arithmetic. Rows whose budgets differ in N_d are batched as
    /// `grouping` says. Latencies are then the batched call's. With
    /// `workers`, each worker runs its episodes `batch` at a time
    /// (`workers × batch` robots). For robots that can be built several times.
    pub batch: usize,
    /// With `batch`: `"by-denoise-steps"` (one batch per N_d) or `"longest"`
    /// (every row in one batch for the longest schedule, each at its own timestep).
    pub grouping: Grouping,
    /// Pipelined inference: the next chunk predicted on a worker thread
    /// while the robot executes the last `lead_steps` actions, its first
    /// `blend_steps` actions blended with the current chunk's
    /// (`{ lead_steps = 2, blend_steps = 2 }`; [`crate::pipeline`]). Not with `batch`.
    pub pipeline: Option<crate::pipeline::PipelineOptions>,
    /// Episodes filmed per variant (the first seeds, on the first
    /// checkpoint): GIFs of the frames the robot showed, captioned with the
    /// stage, N_a and N_d of each chunk, linked from the report (`vadf
    /// eval --video N`). Needs a robot that shows frames (the sim: `[robot]
    /// obs_image = true`). 0: none; at most 100.
    pub videos: usize,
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
            batch: 1,
            grouping: Grouping::ByDenoiseSteps,
            pipeline: None,
            videos: 0,
            variants: Vec::new(),
        }
    }
}

/// One evaluated configuration: a noise scheduler and a budget scheduler.
/// Each table inherits the top-level one (`[noise]`, `[scheduler]`) and
/// overrides only the keys it sets; a table naming another `kind` replaces
/// it (see [`inherit`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalVariant {
    /// Row label in the report.
    pub label: String,
    /// `NoiseScheduler` overrides (default: the top-level `[noise]`).
    #[serde(default)]
    pub noise: Option<toml::Table>,
    /// `Scheduler` overrides (default: the top-level `[scheduler]`).
    #[serde(default)]
    pub scheduler: Option<toml::Table>,
}

/// A variant's tables after inheritance.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedVariant {
    /// Row label (`default` for the single variant of a config without any).
    pub label: String,
    /// Key prefix of its tables in messages (`eval.variants.2.`, or empty).
    pub key: String,
    /// The `NoiseScheduler` table.
    pub noise: toml::Table,
    /// The `Scheduler` table.
    pub scheduler: toml::Table,
}

/// A variant's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VariantResult {
    /// Aggregates.
    pub summary: EvalSummary,
    /// Every episode.
    pub episodes: Vec<EpisodeRecord>,
}

/// `over` applied on top of `base`: keys of `over` win, nested tables merge
/// the same way; when `over` names a different `kind`, it replaces `base`
/// whole (the other plugin's keys would not parse).
pub fn inherit(base: &toml::Table, over: &toml::Table) -> toml::Table {
    let kind = |t: &toml::Table| t.get("kind").and_then(|k| k.as_str()).map(str::to_owned);
    if kind(over).is_some() && kind(over) != kind(base) {
        return over.clone();
    }
    let mut out = base.clone();
    for (k, v) in over {
        let merged = match (out.get(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => {
                toml::Value::Table(inherit(b, o))
            }
            _ => v.clone(),
        };
        out.insert(k.clone(), merged);
    }
    out
}

/// Every variant of `opts` (or the one default variant) with its tables
/// inherited from the top level.
pub fn resolve(comp: &Composition, opts: &EvalOptions) -> Result<Vec<ResolvedVariant>> {
    let table = |key: &str, own: &Option<toml::Table>, at: &str| -> Result<toml::Table> {
        match (comp.table(key), own) {
            (Some(base), Some(o)) => Ok(inherit(base, o)),
            (None, Some(o)) => Ok(o.clone()),
            (Some(base), None) => Ok(base.clone()),
            (None, None) => Err(RuntimeError::Config {
                file: comp.file.clone(),
                key: format!("{at}{key}"),
                message: format!(
                    "missing; evaluation needs a top-level `[{key}]` or the variant's own, with `kind = \"...\"`"
                ),
            }),
        }
    };
    let default = [EvalVariant {
        label: "default".into(),
        noise: None,
        scheduler: None,
    }];
    let variants: &[EvalVariant] = if opts.variants.is_empty() {
        &default
    } else {
        &opts.variants
    };
    variants
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let key = if opts.variants.is_empty() {
                String::new()
            } else {
                format!("eval.variants.{i}.")
            };
            Ok(ResolvedVariant {
                label: v.label.clone(),
                noise: table("noise", &v.noise, &key)?,
                scheduler: table("scheduler", &v.scheduler, &key)?,
                key,
            })
        })
        .collect()
}

/// The `[eval]` options, each variant's tables (after inheritance) checked.
pub fn eval_options(comp: &Composition) -> Result<EvalOptions> {
    let opts: EvalOptions = comp.section("eval")?;
    if opts.episodes == 0 {
        return Err(RuntimeError::Config {
            file: comp.file.clone(),
            key: "eval.episodes".into(),
            message: "0 is out of range; valid: 1 ..".into(),
        });
    }
    if opts.workers == 0 || opts.workers > 64 {
        return Err(RuntimeError::Config {
            file: comp.file.clone(),
            key: "eval.workers".into(),
            message: format!("{} is out of range; valid: 1 ..= 64", opts.workers),
        });
    }
    if opts.batch == 0 || opts.batch > 256 {
        return Err(RuntimeError::Config {
            file: comp.file.clone(),
            key: "eval.batch".into(),
            message: format!("{} is out of range; valid: 1 ..= 256", opts.batch),
        });
    }
    if opts.videos > 100 {
        return Err(RuntimeError::Config {
            file: comp.file.clone(),
            key: "eval.videos".into(),
            message: format!(
                "{} is out of range; valid: 0 ..= 100 (each video holds every frame of its episode)",
                opts.videos
            ),
        });
    }
    if let Some(p) = &opts.pipeline {
        let bad = |message: String| RuntimeError::Config {
            file: comp.file.clone(),
            key: "eval.pipeline".into(),
            message,
        };
        if opts.batch > 1 {
            return Err(bad(format!(
                "not with batch = {}: a batched evaluation steps its episodes together; set batch = 1",
                opts.batch
            )));
        }
        p.validate(comp.config.policy.horizon)
            .map_err(|e| bad(e.to_string()))?;
    }
    if !opts.variants.is_empty() {
        for v in resolve(comp, &opts)? {
            let ctx = comp.context(&format!("{}noise", v.key))?;
            comp.registry
                .validate(&ctx, PluginKind::NoiseScheduler, &v.noise)?;
            let ctx = comp.context(&format!("{}scheduler", v.key))?;
            crate::config::check_action_steps(&ctx, &v.scheduler, "")?;
            comp.registry
                .validate(&ctx, PluginKind::Scheduler, &v.scheduler)?;
        }
    }
    Ok(opts)
}

/// Refuses more than one robot for a physical one: `[eval] workers` and
/// `[eval] batch` (`key`) build one robot each, and hardware may be moved by
/// one controller at a time.
pub fn check_copies(file: &Path, spec: &RobotSpec, key: &str, copies: usize) -> Result<()> {
    if spec.physical && copies > 1 {
        return Err(RuntimeError::Config {
            file: file.to_path_buf(),
            key: format!("eval.{key}"),
            message: format!(
                "{key} = {copies} would build {copies} robots, but `{}` is physical \
                 hardware that one controller at a time may move; set `[eval] {key} = 1`",
                spec.name
            ),
        });
    }
    Ok(())
}

/// What every evaluation worker shares.
struct EvalRun<'a> {
    comp: &'a Composition,
    ckpt_comp: Composition,
    checkpoint: &'a Path,
    opts: EvalOptions,
    workers: usize,
    /// Robots (episodes side by side) per worker.
    batch: usize,
}

impl EvalRun<'_> {
    /// Worker `w` runs episodes w, w + workers, ...; it builds its own
    /// scheduler and policy.
    fn run_worker(
        &self,
        w: usize,
        v: &ResolvedVariant,
        robots: &mut [Box<dyn vadf_api::RobotIo>],
        on_episode: &(dyn Fn(&EpisodeRecord) + Sync),
    ) -> Result<Vec<EpisodeRecord>> {
        let episodes: Vec<usize> = (w..self.opts.episodes).step_by(self.workers).collect();
        if self.batch > 1 {
            return self.run_batched(v, robots, &episodes, on_episode);
        }
        let robot = robots[0].as_mut();
        let mut scheduler = self.scheduler(v)?;
        let mut policy = self.policy(v)?;
        let mut out = Vec::new();
        for e in episodes {
            let seed = self.opts.first_seed + e as u64;
            policy.rng = self.episode_rng(seed);
            let rec = match self.opts.pipeline {
                None => run_episode(
                    robot,
                    &mut policy,
                    scheduler.as_mut(),
                    seed,
                    self.opts.max_steps,
                )?,
                Some(p) => crate::pipeline::run_episode_pipelined(
                    robot,
                    &mut policy,
                    scheduler.as_mut(),
                    seed,
                    self.opts.max_steps,
                    p,
                )?,
            };
            on_episode(&rec);
            out.push(rec);
        }
        Ok(out)
    }

    /// The variant's budget scheduler.
    fn scheduler(&self, v: &ResolvedVariant) -> Result<Box<dyn vadf_api::Scheduler>> {
        let comp = self.comp;
        Ok(comp
            .registry
            .build_scheduler(&comp.context(&format!("{}scheduler", v.key))?, &v.scheduler)?)
    }

    /// The checkpoint's policy with the variant's noise scheduler.
    fn policy(&self, v: &ResolvedVariant) -> Result<Policy> {
        let (comp, ck) = (self.comp, &self.ckpt_comp);
        let noise = comp
            .registry
            .build_noise_scheduler(&comp.context(&format!("{}noise", v.key))?, &v.noise)?;
        let denoiser = ck.registry.build_denoiser(
            &ck.context("backbone")?,
            ck.require("backbone", "the checkpoint")?,
        )?;
        Policy::from_checkpoint(
            self.checkpoint,
            denoiser,
            noise,
            self.opts.weights,
            Some(&comp.config.policy),
            comp.device()?,
            comp.config.seed,
        )
    }

    /// The policy's noise for the episode of reset seed `seed`.
    fn episode_rng(&self, seed: u64) -> vadf_api::rng::Rng {
        seeded(self.comp.config.seed ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15))
    }

    /// Every episode of one variant, in seed order.
    fn run_variant(
        &self,
        v: &ResolvedVariant,
        robots: &mut [Box<dyn vadf_api::RobotIo>],
        on_episode: &(dyn Fn(&EpisodeRecord) + Sync),
    ) -> Result<Vec<EpisodeRecord>> {
        let per_worker: Vec<Result<Vec<EpisodeRecord>>> = if self.workers == 1 {
            vec![self.run_worker(0, v, robots, on_episode)]
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = robots
                    .chunks_mut(self.batch)
                    .enumerate()
                    .map(|(w, robots)| s.spawn(move || self.run_worker(w, v, robots, on_episode)))
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join().unwrap_or_else(|p| {
                            Err(RuntimeError::invalid(
                                "evaluation",
                                format!(
                                    "an evaluation worker panicked: {}",
                                    vadf_api::error::panic_message(&*p)
                                ),
                            ))
                        })
                    })
                    .collect()
            })
        };
        let mut by_worker = Vec::with_capacity(self.workers);
        for r in per_worker {
            by_worker.push(r?.into_iter());
        }
        // Back into seed order: episode e came from worker e % workers.
        Ok((0..self.opts.episodes)
            .filter_map(|e| by_worker[e % self.workers].next())
            .collect())
    }
}

/// Restores libtorch's thread count when dropped (workers run one thread each).
struct ThreadCount(Option<i32>);

impl Drop for ThreadCount {
    fn drop(&mut self) {
        if let Some(n) = self.0 {
            tch::set_num_threads(n);
        }
    }
}

/// Evaluates a checkpoint with every variant of the config's `[eval]`,
/// the robot of the config. Progress goes to `on_episode` (variant label, episode).
pub fn evaluate(
    comp: &Composition,
    checkpoint: &Path,
    on_episode: impl FnMut(&str, &EpisodeRecord) + Send,
) -> Result<Vec<VariantResult>> {
    evaluate_with(comp, checkpoint, &|robot| Ok(robot), on_episode)
}

/// [`evaluate`] with each worker's robot passed through `wrap` after it is
/// built from `[robot]` (a benchmark observing what the robot reports).
pub fn evaluate_with(
    comp: &Composition,
    checkpoint: &Path,
    wrap: &dyn Fn(Box<dyn vadf_api::RobotIo>) -> Result<Box<dyn vadf_api::RobotIo>>,
    on_episode: impl FnMut(&str, &EpisodeRecord) + Send,
) -> Result<Vec<VariantResult>> {
    let opts = eval_options(comp)?;
    let variants = resolve(comp, &opts)?;
    let ckpt_text = checkpoint::read_config(checkpoint)?;
    let mut ckpt_comp =
        Composition::from_str(&checkpoint.join(checkpoint::files::CONFIG), &ckpt_text)?;
    ckpt_comp.load_plugins(&comp.allowed)?;
    let workers = opts.workers.min(opts.episodes);
    // robots per worker: its episodes side by side, at most `batch`
    let batch = opts.batch.min(opts.episodes.div_ceil(workers));
    let robots_needed = workers * batch;
    let build = || -> Result<Box<dyn vadf_api::RobotIo>> {
        wrap(comp.registry.build_robot(
            &comp.context("robot")?,
            comp.require("robot", "evaluation")?,
        )?)
    };
    // One robot first: a physical one must not be built a second time.
    let mut robots = vec![build()?];
    check_copies(&comp.file, robots[0].spec(), "workers", opts.workers)?;
    check_copies(&comp.file, robots[0].spec(), "batch", opts.batch)?;
    for _ in 1..robots_needed {
        robots.push(build()?);
    }
    let _threads = ThreadCount((workers > 1).then(|| {
        let before = tch::get_num_threads();
        tch::set_num_threads(1);
        before
    }));
    let run = EvalRun {
        comp,
        ckpt_comp,
        checkpoint,
        opts,
        workers,
        batch,
    };
    let on_episode = std::sync::Mutex::new(on_episode);
    let mut results: Vec<VariantResult> = Vec::new();
    for v in &variants {
        let label = &v.label;
        let report = |rec: &EpisodeRecord| {
            (on_episode.lock().unwrap_or_else(|p| p.into_inner()))(label, rec)
        };
        let episodes = run.run_variant(v, &mut robots, &report)?;
        let mut summary = EvalSummary::from_episodes(label.clone(), &episodes);
        if let Some(base) = results.first() {
            summary.compare_to(&base.summary);
        }
        results.push(VariantResult { summary, episodes });
    }
    if let Some(first) = results.first_mut() {
        let base = first.summary.clone();
        first.summary.compare_to(&base);
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::{check_copies, inherit};
    use std::path::Path;
    use vadf_api::RobotSpec;

    fn spec(physical: bool) -> RobotSpec {
        RobotSpec {
            name: "arm".into(),
            state_dim: 1,
            action_dim: 1,
            control_hz: 10.0,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            max_steps: 5,
            frame_size: None,
            physical,
        }
    }

    #[test]
    fn a_physical_robot_gets_one_worker_and_no_batch() {
        let f = Path::new("run.toml");
        for key in ["workers", "batch"] {
            let e = check_copies(f, &spec(true), key, 2)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("run.toml")
                    && e.contains(&format!("eval.{key}"))
                    && e.contains("`arm` is physical")
                    && e.contains(&format!("set `[eval] {key} = 1`")),
                "{e}"
            );
            check_copies(f, &spec(true), key, 1).unwrap();
            check_copies(f, &spec(false), key, 8).unwrap();
        }
    }

    fn table(s: &str) -> toml::Table {
        toml::from_str(s).unwrap()
    }

    #[test]
    fn a_variant_overrides_only_what_it_sets() {
        let base = table(
            "kind = \"hvts\"\ntable = \"t.toml\"\n[oracle]\nkind = \"trajectory\"\nn_stages = 5\n",
        );
        let got = inherit(
            &base,
            &table("fallback_after = 3\n[oracle]\nn_stages = 3\n"),
        );
        assert_eq!(got["kind"].as_str(), Some("hvts"));
        assert_eq!(got["table"].as_str(), Some("t.toml"));
        assert_eq!(got["fallback_after"].as_integer(), Some(3));
        assert_eq!(got["oracle"]["kind"].as_str(), Some("trajectory"));
        assert_eq!(got["oracle"]["n_stages"].as_integer(), Some(3));
    }

    #[test]
    fn another_kind_replaces_the_table() {
        let base = table("kind = \"hvts\"\ntable = \"t.toml\"\n");
        let got = inherit(&base, &table("kind = \"fixed\"\nn_denoise_steps = 10\n"));
        assert_eq!(got, table("kind = \"fixed\"\nn_denoise_steps = 10\n"));
    }
}
