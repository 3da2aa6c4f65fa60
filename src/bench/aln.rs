//! `vadf bench aln`: uniform vs ALN (+ trajectory re-weighting) trained from
//! the same seeds on the same data, compared on convergence and step time.
//!
//! Two arms, identical except for `[train.timestep_sampler]` and
//! `[train.episode_sampler]`:
//!
//! - `uniform`: `uniform` + `uniform` (Diffusion Policy's training),
//! - `aln`: the config's own sampler tables (`aln` + `aln-reweight` in
//!   `examples/configs/bench-aln.toml`).
//!
//! Every seed trains both arms with that seed as the run seed (model init,
//! train/validation split, batches, noise); the dataset is the config's
//! (give the dataset a fixed `seed` so every run sees the same demos). The
//! validation loss is the trainer's [`vadf_runtime::trainer::Trainer::validate`]:
//! the unweighted ε/x₀ MSE on the held-out episodes with uniform timesteps
//! and noise drawn from a stream seeded by the run seed alone, so both arms
//! of a seed are scored on the same windows, timesteps and noise; no ALN
//! weight or debiasing enters it.
//!
//! Timing: the samplers of every run are wrapped in a probe that records,
//! per optimiser step, the wall time from the timestep sampler's `sample`
//! (the first thing a training step does) to the end of the episode
//! sampler's `update` (the last), and the time spent inside the two
//! samplers. Validation and logging fall outside. Runs alternate between
//! the arms (seed 0: uniform then aln, seed 1: aln then uniform, …) so that
//! a change of machine load hits both arms alike; the overhead is reported
//! two ways: end to end, `median step(aln) / median step(uniform) − 1` per
//! seed pair, and directly, `(sampler time(aln) − sampler time(uniform)) /
//! step(uniform)`, which the rest of the step (identical work in both arms)
//! cannot blur.
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use vadf_api::rng::Rng;
use vadf_api::{ComponentState, EpisodeSampler, Result, TimestepSampler, TrainProgress, VadfError};

use vadf_runtime::trainer::{self, RunSpec, TrainSummary};
use vadf_runtime::Composition;

use super::stats::{median, MeanStd};

/// The overhead `vadf bench aln` is held to (issue #5): ALN's step time at
/// most 3 % above uniform's.
pub const OVERHEAD_TARGET: f64 = 0.03;

/// Factor on the uniform arm's final mean validation loss that gives the
/// default target loss.
pub const DEFAULT_TARGET_FACTOR: f64 = 1.1;

/// What `vadf bench aln` runs.
#[derive(Debug, Clone, PartialEq)]
pub struct AlnBenchOptions {
    /// The config (its sampler tables are the ALN arm).
    pub config: PathBuf,
    /// Seeds per arm: the config's seed, +1, … (at least 1; the issue asks for ≥ 3).
    pub seeds: usize,
    /// Optimiser steps per run (default: the config's `train.steps`).
    pub steps: Option<usize>,
    /// Target validation loss (default: uniform's final mean × [`DEFAULT_TARGET_FACTOR`]).
    pub target_loss: Option<f64>,
    /// Output folder: `report.json`, `report.md`, `val_loss.svg`, `runs/<arm>/seed-<s>/`.
    pub out: PathBuf,
    /// torch intra-op threads (default: tch's current count).
    pub threads: Option<i32>,
    /// Print one line per finished run to stderr.
    pub verbose: bool,
    /// Plugin libraries the config may load.
    pub allow: vadf_runtime::AllowList,
}

fn show_opt(s: &Option<MeanStd>, digits: usize) -> String {
    s.map(|s| format!("{s:.digits$}"))
        .unwrap_or_else(|| "–".into())
}

/// The first validation step whose loss is at or below `target`.
pub fn steps_to_target(val_losses: &[(usize, f64)], target: f64) -> Option<usize> {
    val_losses
        .iter()
        .find(|(_, l)| *l <= target)
        .map(|&(s, _)| s)
}

/// Per-step times recorded by [`TimedTimesteps`] / [`TimedEpisodes`].
#[derive(Debug, Default, Clone)]
pub struct StepProbe {
    start: Option<Instant>,
    sampler_s: f64,
    /// Wall time of each training step, ms (timestep `sample` → episode `update` done).
    pub step_ms: Vec<f64>,
    /// Time spent inside the two samplers in each step, ms.
    pub sampler_ms: Vec<f64>,
}

type Probe = Arc<Mutex<StepProbe>>;

fn timed<T>(probe: &Probe, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let r = f();
    let dt = t0.elapsed().as_secs_f64();
    if let Ok(mut p) = probe.lock() {
        p.sampler_s += dt;
    }
    r
}

/// A timestep sampler that times its inner one; `sample` marks a step's start.
pub struct TimedTimesteps {
    inner: Box<dyn TimestepSampler>,
    probe: Probe,
}

impl TimestepSampler for TimedTimesteps {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        if let Ok(mut p) = self.probe.lock() {
            p.start = Some(Instant::now());
            p.sampler_s = 0.0;
        }
        timed(&self.probe, || self.inner.sample(batch_size, rng))
    }
    fn loss_weights(&self, ts: &[i64]) -> Vec<f32> {
        timed(&self.probe, || self.inner.loss_weights(ts))
    }
    fn update(&mut self, ts: &[i64], losses: &[f32], progress: TrainProgress) -> Result<()> {
        timed(&self.probe, || self.inner.update(ts, losses, progress))
    }
    fn distribution(&self) -> Vec<f32> {
        self.inner.distribution()
    }
    fn save_state(&self) -> Result<ComponentState> {
        self.inner.save_state()
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        self.inner.load_state(state)
    }
}

/// An episode sampler that times its inner one; the end of `update` closes a step.
pub struct TimedEpisodes {
    inner: Box<dyn EpisodeSampler>,
    probe: Probe,
}

impl EpisodeSampler for TimedEpisodes {
    fn init(&mut self, windows_per_episode: &[usize]) -> Result<()> {
        self.inner.init(windows_per_episode)
    }
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<usize>> {
        timed(&self.probe, || self.inner.sample(batch_size, rng))
    }
    fn update(&mut self, eps: &[usize], losses: &[f32], progress: TrainProgress) -> Result<()> {
        let r = timed(&self.probe, || self.inner.update(eps, losses, progress));
        if let Ok(mut p) = self.probe.lock() {
            if let Some(t0) = p.start.take() {
                let step = t0.elapsed().as_secs_f64() * 1e3;
                let s = p.sampler_s * 1e3;
                p.step_ms.push(step);
                p.sampler_ms.push(s);
            }
        }
        r
    }
    fn weights(&self) -> Vec<f32> {
        self.inner.weights()
    }
    fn save_state(&self) -> Result<ComponentState> {
        self.inner.save_state()
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        self.inner.load_state(state)
    }
}

/// One training run of an arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// Run seed.
    pub seed: u64,
    /// Position in the run sequence (0 = first run of the bench).
    pub order: usize,
    /// `(step, validation loss)`.
    pub val_losses: Vec<(usize, f64)>,
    /// Validation loss at the step budget.
    pub final_val_loss: f64,
    /// First validation step at or below the target loss.
    pub steps_to_target: Option<usize>,
    /// Training steps the probe timed (all of them).
    pub timed_steps: usize,
    /// Median step wall time, ms.
    pub median_step_ms: f64,
    /// Median time inside the samplers per step, ms.
    pub median_sampler_ms: f64,
    /// Mean time inside the samplers per step, ms.
    pub mean_sampler_ms: f64,
    /// Entropy of π(k) at the end, nats (ln K is uniform).
    pub final_sampler_entropy: f64,
    /// Min / max trajectory weight at the end (mean-1 weights of a
    /// re-weighting sampler; `None` for `uniform`, whose weights are window shares).
    pub trajectory_weight_range: Option<(f32, f32)>,
    /// Held-out episodes (identical across arms for a seed).
    pub val_episodes: Vec<usize>,
    /// Wall time of the whole run including validation, s.
    pub wall_s: f64,
    /// The run folder.
    pub dir: PathBuf,
}

/// One arm over all seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmResult {
    /// `uniform` or `aln`.
    pub name: String,
    /// Kinds of its timestep and episode samplers.
    pub samplers: (String, String),
    /// One per seed, in seed order.
    pub runs: Vec<RunResult>,
    /// Final validation loss over seeds.
    pub final_val: Option<MeanStd>,
    /// Steps to the target over the seeds that reached it.
    pub steps_to_target: Option<MeanStd>,
    /// Seeds that reached the target.
    pub reached: usize,
    /// Median step time over seeds, ms.
    pub step_ms: Option<MeanStd>,
    /// Median sampler time over seeds, ms.
    pub sampler_ms: Option<MeanStd>,
}

/// ALN's per-step cost relative to uniform.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Overhead {
    /// Per seed pair: median step(aln) / median step(uniform) − 1.
    pub step_ratio: Option<MeanStd>,
    /// (mean sampler time(aln) − mean sampler time(uniform)) / median step(uniform),
    /// per seed pair.
    pub sampler_direct: Option<MeanStd>,
    /// Share of ALN's step spent in its samplers (mean sampler / median step), per seed.
    pub aln_sampler_share: Option<MeanStd>,
    /// The target ([`OVERHEAD_TARGET`]).
    pub target: f64,
}

/// What `vadf bench aln` reports (`report.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlnBenchReport {
    /// The config file.
    pub config: PathBuf,
    /// Steps per run.
    pub steps: usize,
    /// Batch size.
    pub batch_size: usize,
    /// Validation every this many steps.
    pub val_every: usize,
    /// The seeds.
    pub seeds: Vec<u64>,
    /// torch intra-op threads.
    pub threads: i32,
    /// The target validation loss.
    pub target_loss: f64,
    /// Where the target came from.
    pub target_rule: String,
    /// `uniform` then `aln`.
    pub arms: Vec<ArmResult>,
    /// Per seed: final val(aln) − final val(uniform).
    pub paired_final_val_diff: Option<MeanStd>,
    /// Per seed (both reached): steps(aln) − steps(uniform).
    pub paired_steps_diff: Option<MeanStd>,
    /// ALN's per-step overhead.
    pub overhead: Overhead,
    /// Mean validation curve per arm: `(step, mean, std)`.
    pub curves: Vec<(String, Vec<(usize, f64, f64)>)>,
    /// Wall time of the whole bench, s.
    pub wall_s: f64,
}

fn toml_err(what: &str, e: impl std::fmt::Display) -> VadfError {
    VadfError::invalid(what, e.to_string())
}

/// The config text of one run: `seed` set, `train.steps` overridden, the
/// sampler tables replaced by the arm's (uniform: both `uniform`).
pub fn arm_source(
    source: &str,
    arm: &str,
    seed: u64,
    steps: Option<usize>,
) -> Result<(String, (String, String))> {
    let mut t: toml::Table = toml::from_str(source).map_err(|e| toml_err("config", e))?;
    t.insert("seed".into(), toml::Value::Integer(seed as i64));
    let noise_k = t
        .get("noise")
        .and_then(|n| n.get("num_train_timesteps"))
        .and_then(|v| v.as_integer())
        .unwrap_or(100);
    let train = t
        .entry("train")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .ok_or_else(|| VadfError::invalid("train", "must be a table"))?;
    if let Some(s) = steps {
        train.insert("steps".into(), toml::Value::Integer(s as i64));
    }
    train.insert("progress".into(), toml::Value::Boolean(false));
    let kind = |v: Option<&toml::Value>| {
        v.and_then(|t| t.get("kind"))
            .and_then(|k| k.as_str())
            .map(String::from)
    };
    let (ts_kind, es_kind) = match arm {
        "uniform" => {
            let k = train
                .get("timestep_sampler")
                .and_then(|t| t.get("num_train_timesteps"))
                .and_then(|v| v.as_integer())
                .unwrap_or(noise_k);
            let mut ts = toml::Table::new();
            ts.insert("kind".into(), "uniform".into());
            ts.insert("num_train_timesteps".into(), toml::Value::Integer(k));
            let mut es = toml::Table::new();
            es.insert("kind".into(), "uniform".into());
            train.insert("timestep_sampler".into(), toml::Value::Table(ts));
            train.insert("episode_sampler".into(), toml::Value::Table(es));
            ("uniform".to_string(), "uniform".to_string())
        }
        "aln" => {
            let ts = kind(train.get("timestep_sampler")).ok_or_else(|| {
                VadfError::invalid(
                    "train.timestep_sampler",
                    "the bench's ALN arm is the config's [train.timestep_sampler]; add one (e.g. kind = \"aln\")",
                )
            })?;
            let es = kind(train.get("episode_sampler")).unwrap_or_else(|| "uniform".into());
            (ts, es)
        }
        other => {
            return Err(VadfError::invalid(
                "arm",
                format!("unknown arm `{other}`; valid: uniform, aln"),
            ))
        }
    };
    let text = toml::to_string(&t).map_err(|e| toml_err("config", e))?;
    Ok((text, (ts_kind, es_kind)))
}

/// Trains one run of an arm into `dir`, samplers wrapped in a probe.
fn train_run(
    comp: &Composition,
    dir: &Path,
) -> Result<(TrainSummary, StepProbe, f64, std::time::Duration)> {
    let (mut parts, opts) = vadf_runtime::train::train_parts(comp)?;
    let probe: Probe = Arc::default();
    parts.timestep_sampler = Box::new(TimedTimesteps {
        inner: parts.timestep_sampler,
        probe: probe.clone(),
    });
    parts.episode_sampler = Box::new(TimedEpisodes {
        inner: parts.episode_sampler,
        probe: probe.clone(),
    });
    let _ = std::fs::remove_dir_all(dir);
    let run = RunSpec {
        run_dir: dir.to_path_buf(),
        config_toml: vadf_runtime::train::resolved_config(comp)?,
        resume: None,
    };
    let t0 = Instant::now();
    let (summary, parts) = trainer::train(parts, opts, run)?;
    let wall = t0.elapsed();
    let entropy = vadf_aln::timestep::distribution_entropy(&parts.timestep_sampler.distribution());
    drop(parts);
    let p = probe
        .lock()
        .map(|p| p.clone())
        .map_err(|_| VadfError::invalid("bench probe", "poisoned lock"))?;
    Ok((summary, p, entropy, wall))
}

/// The arms, in report order.
const ARMS: [&str; 2] = ["uniform", "aln"];

/// One arm's config, loading the plugin libraries the base config was allowed.
fn arm_composition(base: &Composition, text: &str) -> Result<Composition> {
    let mut c = Composition::from_str(&base.file, text)?;
    c.load_plugins(&base.allowed)?;
    Ok(c)
}

/// Runs the bench: both arms × `seeds`, alternating, then the report files.
pub fn bench_aln(opts: &AlnBenchOptions) -> Result<AlnBenchReport> {
    check_options(opts)?;
    let t_all = Instant::now();
    let mut base = Composition::load(&opts.config)?;
    base.load_plugins(&opts.allow)?;
    let first_seed = base.config.seed;
    let seeds: Vec<u64> = (0..opts.seeds as u64).map(|i| first_seed + i).collect();
    let train_opts = bench_train_options(&base, opts.steps)?;
    let threads = tch::get_num_threads();
    let ArmRuns { runs, kinds } = run_arms(&base, &seeds, opts)?;
    let mut report = summarise(
        &opts.config,
        &train_opts,
        seeds,
        threads,
        opts.target_loss,
        runs,
        kinds,
    );
    report.wall_s = t_all.elapsed().as_secs_f64();
    write_report(&opts.out, &report)?;
    Ok(report)
}

/// Refuses options the bench cannot run with, and sets torch's intra-op
/// threads when given.
fn check_options(opts: &AlnBenchOptions) -> Result<()> {
    if opts.seeds == 0 {
        return Err(VadfError::invalid("--seeds", "must be at least 1"));
    }
    if let Some(t) = opts.target_loss {
        if !(t > 0.0 && t.is_finite()) {
            return Err(VadfError::invalid(
                "--target-loss",
                format!("{t} must be a positive number"),
            ));
        }
    }
    if let Some(n) = opts.threads {
        if n < 1 {
            return Err(VadfError::invalid("--threads", "must be at least 1"));
        }
        tch::set_num_threads(n);
    }
    Ok(())
}

/// Checks that both arms compose before the first (long) run, and returns
/// the training options (the ALN arm's; both arms share them), which must
/// hold out validation episodes.
fn bench_train_options(
    base: &Composition,
    steps: Option<usize>,
) -> Result<vadf_runtime::trainer::TrainOptions> {
    let mut train_opts = None;
    for arm in ARMS {
        let (text, _) = arm_source(&base.source, arm, base.config.seed, steps)?;
        let c = arm_composition(base, &text)?;
        c.validate()?;
        train_opts = Some(vadf_runtime::train::train_options(&c)?);
    }
    let train_opts = train_opts.ok_or_else(|| VadfError::invalid("train", "no options"))?;
    if train_opts.val_ratio <= 0.0 {
        return Err(VadfError::Config {
            file: base.file.clone(),
            key: "train.val_ratio".into(),
            message: "the bench compares validation losses; set val_ratio > 0".into(),
        });
    }
    Ok(train_opts)
}

/// The runs of both arms (`[uniform, aln]`, each in seed order) and the
/// arms' sampler kinds.
struct ArmRuns {
    runs: [Vec<RunResult>; 2],
    kinds: [(String, String); 2],
}

/// Trains every seed on both arms, alternating which arm goes first (seed 0:
/// uniform then aln, seed 1: aln then uniform, …).
fn run_arms(base: &Composition, seeds: &[u64], opts: &AlnBenchOptions) -> Result<ArmRuns> {
    let mut runs: [Vec<RunResult>; 2] = [Vec::new(), Vec::new()];
    let mut kinds: [(String, String); 2] = Default::default();
    let mut order = 0;
    for (si, &seed) in seeds.iter().enumerate() {
        let arm_order: [usize; 2] = if si % 2 == 0 { [0, 1] } else { [1, 0] };
        for ai in arm_order {
            let arm = ARMS[ai];
            let (r, k) = one_run(base, opts, arm, seed, order)?;
            if opts.verbose {
                print_run(&r, arm, 2 * seeds.len());
            }
            order += 1;
            runs[ai].push(r);
            kinds[ai] = k;
        }
    }
    Ok(ArmRuns { runs, kinds })
}

/// Trains `arm` with `seed` (the `order`-th run of the bench) into
/// `<out>/runs/<arm>/seed-<seed>/`; returns its result (steps to target left
/// to [`summarise`]) and the arm's sampler kinds.
fn one_run(
    base: &Composition,
    opts: &AlnBenchOptions,
    arm: &str,
    seed: u64,
    order: usize,
) -> Result<(RunResult, (String, String))> {
    let (text, k) = arm_source(&base.source, arm, seed, opts.steps)?;
    let comp = arm_composition(base, &text)?;
    let dir = opts.out.join("runs").join(arm).join(format!("seed-{seed}"));
    let (s, probe, entropy, wall) = train_run(&comp, &dir)?;
    let r = RunResult {
        seed,
        order,
        val_losses: s.val_losses.clone(),
        final_val_loss: s.final_val_loss.unwrap_or(f64::NAN),
        steps_to_target: None,
        timed_steps: probe.step_ms.len(),
        median_step_ms: median(&probe.step_ms),
        median_sampler_ms: median(&probe.sampler_ms),
        mean_sampler_ms: probe.sampler_ms.iter().sum::<f64>()
            / probe.sampler_ms.len().max(1) as f64,
        final_sampler_entropy: entropy,
        trajectory_weight_range: weight_range(&k.1, &s.trajectory_weights),
        val_episodes: s.val_episodes.clone(),
        wall_s: wall.as_secs_f64(),
        dir: dir.clone(),
    };
    Ok((r, k))
}

/// Min / max trajectory weight of a re-weighting episode sampler (`None` for
/// `uniform`, whose weights are window shares, and for no weights).
fn weight_range(episode_sampler: &str, w: &[f32]) -> Option<(f32, f32)> {
    (episode_sampler != "uniform" && !w.is_empty()).then(|| {
        (
            w.iter().copied().fold(f32::INFINITY, f32::min),
            w.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        )
    })
}

/// Prints a finished run's line to stderr (`total`: runs in the bench).
fn print_run(r: &RunResult, arm: &str, total: usize) {
    eprintln!(
        "[{}/{}] {arm:<7} seed {}: val {:.5}, step {:.2} ms (samplers {:.3} ms), {:.0} s",
        r.order + 1,
        total,
        r.seed,
        r.final_val_loss,
        r.median_step_ms,
        r.mean_sampler_ms,
        r.wall_s
    );
}

/// The report from the runs of both arms (`[uniform, aln]`, seed order):
/// the target (given, or uniform's final mean × [`DEFAULT_TARGET_FACTOR`]),
/// steps to it, final losses, paired differences, overhead, mean curves.
pub fn summarise(
    config: &Path,
    train: &vadf_runtime::trainer::TrainOptions,
    seeds: Vec<u64>,
    threads: i32,
    target: Option<f64>,
    mut runs: [Vec<RunResult>; 2],
    kinds: [(String, String); 2],
) -> AlnBenchReport {
    let (target_loss, target_rule) = target_of(target, &runs[0]);
    for rs in runs.iter_mut() {
        for r in rs.iter_mut() {
            r.steps_to_target = steps_to_target(&r.val_losses, target_loss);
        }
    }
    let arms: Vec<ArmResult> = runs
        .iter()
        .zip(kinds)
        .zip(ARMS)
        .map(|((rs, k), name)| arm_result(name, k, rs))
        .collect();
    let pairs = SeedPairs::new(&runs);
    let paired_final_val_diff = pairs.diff(|u, a| Some(a.final_val_loss - u.final_val_loss));
    let paired_steps_diff = pairs.diff(|u, a| match (u.steps_to_target, a.steps_to_target) {
        (Some(x), Some(y)) => Some(y as f64 - x as f64),
        _ => None,
    });
    let overhead = overhead(&pairs, &runs[1]);
    let curves = runs
        .iter()
        .zip(ARMS)
        .map(|(rs, name)| (name.to_string(), mean_curve(rs)))
        .collect();
    AlnBenchReport {
        config: config.to_path_buf(),
        steps: train.steps,
        batch_size: train.batch_size,
        val_every: train.val_every,
        seeds,
        threads,
        target_loss,
        target_rule,
        arms,
        paired_final_val_diff,
        paired_steps_diff,
        overhead,
        curves,
        wall_s: 0.0,
    }
}

/// The finite final validation losses of runs.
fn final_losses(rs: &[RunResult]) -> Vec<f64> {
    rs.iter()
        .map(|r| r.final_val_loss)
        .filter(|x| x.is_finite())
        .collect()
}

/// The target loss and where it came from: the given one, else the uniform
/// arm's final mean × [`DEFAULT_TARGET_FACTOR`].
fn target_of(target: Option<f64>, uniform: &[RunResult]) -> (f64, String) {
    match target {
        Some(t) => (t, "given (--target-loss)".to_string()),
        None => {
            let m = MeanStd::nonempty(&final_losses(uniform))
                .map(|s| s.mean)
                .unwrap_or(f64::NAN);
            (
                m * DEFAULT_TARGET_FACTOR,
                format!("uniform arm's final mean validation loss × {DEFAULT_TARGET_FACTOR}"),
            )
        }
    }
}

/// One arm's summary over its runs (steps to target already set).
fn arm_result(name: &str, samplers: (String, String), rs: &[RunResult]) -> ArmResult {
    let reached: Vec<f64> = rs
        .iter()
        .filter_map(|r| r.steps_to_target.map(|s| s as f64))
        .collect();
    ArmResult {
        name: name.into(),
        samplers,
        final_val: MeanStd::nonempty(&final_losses(rs)),
        steps_to_target: MeanStd::nonempty(&reached),
        reached: reached.len(),
        step_ms: MeanStd::nonempty(&rs.iter().map(|r| r.median_step_ms).collect::<Vec<_>>()),
        sampler_ms: MeanStd::nonempty(&rs.iter().map(|r| r.mean_sampler_ms).collect::<Vec<_>>()),
        runs: rs.to_vec(),
    }
}

/// `(uniform, aln)` runs of the same seed, in uniform's seed order.
struct SeedPairs<'a>(Vec<(&'a RunResult, &'a RunResult)>);

impl<'a> SeedPairs<'a> {
    /// Pairs the runs of `[uniform, aln]` by seed.
    fn new(runs: &'a [Vec<RunResult>; 2]) -> Self {
        SeedPairs(
            runs[0]
                .iter()
                .filter_map(|u| runs[1].iter().find(|a| a.seed == u.seed).map(|a| (u, a)))
                .collect(),
        )
    }

    /// Mean ± std of `f(uniform, aln)` over the pairs where it is finite.
    fn diff(&self, f: impl Fn(&RunResult, &RunResult) -> Option<f64>) -> Option<MeanStd> {
        let v: Vec<f64> = self
            .0
            .iter()
            .filter_map(|(u, a)| f(u, a))
            .filter(|x| x.is_finite())
            .collect();
        MeanStd::nonempty(&v)
    }
}

/// ALN's per-step overhead: end to end and direct per seed pair, and the
/// share of its step spent in its samplers per `aln` run.
fn overhead(pairs: &SeedPairs, aln: &[RunResult]) -> Overhead {
    Overhead {
        step_ratio: pairs.diff(|u, a| Some(a.median_step_ms / u.median_step_ms - 1.0)),
        sampler_direct: pairs
            .diff(|u, a| Some((a.mean_sampler_ms - u.mean_sampler_ms) / u.median_step_ms)),
        aln_sampler_share: MeanStd::nonempty(
            &aln.iter()
                .map(|a| a.mean_sampler_ms / a.median_step_ms)
                .filter(|x| x.is_finite())
                .collect::<Vec<_>>(),
        ),
        target: OVERHEAD_TARGET,
    }
}

/// `(step, mean, std)` of the validation loss over runs, at the steps every run validated.
pub fn mean_curve(runs: &[RunResult]) -> Vec<(usize, f64, f64)> {
    let Some(first) = runs.first() else {
        return Vec::new();
    };
    first
        .val_losses
        .iter()
        .filter_map(|&(step, _)| {
            let v: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.val_losses.iter().find(|p| p.0 == step).map(|p| p.1))
                .collect();
            (v.len() == runs.len())
                .then(|| MeanStd::nonempty(&v))
                .flatten()
                .map(|s| (step, s.mean, s.std))
        })
        .collect()
}

impl AlnBenchReport {
    /// The stdout table (also the head of `report.md`).
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<8} {:<22} {:>20} {:>8} {:>22} {:>16} {:>14}\n",
            "arm",
            "samplers",
            "final val loss",
            "reached",
            "steps to target",
            "step ms",
            "sampler ms"
        );
        for a in &self.arms {
            s.push_str(&format!(
                "{:<8} {:<22} {:>20} {:>8} {:>22} {:>16} {:>14}\n",
                a.name,
                format!("{}+{}", a.samplers.0, a.samplers.1),
                show_opt(&a.final_val, 5),
                format!("{}/{}", a.reached, a.runs.len()),
                show_opt(&a.steps_to_target, 0),
                show_opt(&a.step_ms, 2),
                show_opt(&a.sampler_ms, 3),
            ));
        }
        s
    }

    /// The lines under the table: target, paired differences, overhead.
    pub fn notes(&self) -> String {
        let pct = |s: &Option<MeanStd>| {
            s.map(|s| format!("{:+.2} % ± {:.2} %", 100.0 * s.mean, 100.0 * s.std))
                .unwrap_or_else(|| "–".into())
        };
        let o = &self.overhead;
        let verdict = match o.step_ratio.zip(o.sampler_direct) {
            Some((r, d)) => {
                let ok = |x: f64| if x <= o.target { "meets" } else { "misses" };
                format!(
                    "end to end {} the ≤ {:.0} % target, the direct estimate {} it",
                    ok(r.mean),
                    100.0 * o.target,
                    ok(d.mean)
                )
            }
            None => "no pair to compare".into(),
        };
        format!(
            "target val loss {:.5} ({}); steps to target: first validation (every {} steps) at or below it, over the seeds that reached it\n\
             paired (aln − uniform, same seed): final val loss {}, steps to target {}\n\
             ALN overhead per step: end to end {} (median step, per seed pair), direct {} (sampler time difference / uniform step), \
             ALN sampler share {}; {verdict}\n\
             {} seeds × {} steps, batch {}, {} torch threads, {:.0} s\n",
            self.target_loss,
            self.target_rule,
            self.val_every,
            show_opt(&self.paired_final_val_diff, 5),
            show_opt(&self.paired_steps_diff, 0),
            pct(&o.step_ratio),
            pct(&o.sampler_direct),
            pct(&o.aln_sampler_share),
            self.seeds.len(),
            self.steps,
            self.batch_size,
            self.threads,
            self.wall_s
        )
    }

    /// `report.md`: table, notes, per-run rows.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# vadf bench aln\n\nconfig: `{}`\n\n```\n{}```\n\n{}\n",
            self.config.display(),
            self.table(),
            self.notes().replace('\n', "\n\n")
        );
        s.push_str("| arm | seed | order | final val | steps to target | step ms (median) | sampler ms (mean) | H(π) end | trajectory weights |\n|---|---|---|---|---|---|---|---|---|\n");
        for a in &self.arms {
            for r in &a.runs {
                s.push_str(&format!(
                    "| {} | {} | {} | {:.5} | {} | {:.2} | {:.3} | {:.3} | {} |\n",
                    a.name,
                    r.seed,
                    r.order,
                    r.final_val_loss,
                    r.steps_to_target
                        .map(|x| x.to_string())
                        .unwrap_or_else(|| "not reached".into()),
                    r.median_step_ms,
                    r.mean_sampler_ms,
                    r.final_sampler_entropy,
                    r.trajectory_weight_range
                        .map(|(lo, hi)| format!("{lo:.2}–{hi:.2}"))
                        .unwrap_or_else(|| "uniform".into())
                ));
            }
        }
        s.push_str("\n![validation loss](val_loss.svg)\n");
        s
    }
}

/// Writes `report.json`, `report.md` and `val_loss.svg` into `out`.
pub fn write_report(out: &Path, report: &AlnBenchReport) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| VadfError::io(out, e))?;
    let js = out.join("report.json");
    crate::report::write_json(&js, report)?;
    let md = out.join("report.md");
    crate::report::write_text(&md, &report.markdown())?;
    let svg = out.join("val_loss.svg");
    curve_plot(&svg, report)?;
    Ok(vec![js, md, svg])
}

/// Draws `val_loss.svg` ([`draw_curves`]); errors name the file.
fn curve_plot(path: &Path, r: &AlnBenchReport) -> Result<()> {
    draw_curves(path, r)
        .map_err(|err| VadfError::invalid(format!("plot {}", path.display()), err.to_string()))
}

/// A drawing operation's result on the SVG backend.
type PlotResult<T> = std::result::Result<T, DrawingAreaErrorKind<std::io::Error>>;

/// The validation-loss chart: steps × log loss.
type LossChart<'c, 'a> =
    ChartContext<'c, SVGBackend<'a>, Cartesian2d<RangedCoordf64, LogCoord<f64>>>;

/// The plot's ranges: steps `0..x1`, loss `lo..hi`.
#[derive(Debug, Clone, Copy)]
struct Axes {
    x1: f64,
    lo: f64,
    hi: f64,
}

impl Axes {
    /// Every run's finite positive losses with a 10 % margin (else
    /// `1e-3..1`), and steps up to the budget.
    fn of(r: &AlnBenchReport) -> Self {
        let all: Vec<f64> = r
            .arms
            .iter()
            .flat_map(|a| a.runs.iter().flat_map(|x| x.val_losses.iter().map(|p| p.1)))
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let (lo, hi) = all
            .iter()
            .fold((f64::INFINITY, 0f64), |(a, b), &v| (a.min(v), b.max(v)));
        let (lo, hi) = if hi > lo && lo.is_finite() {
            (lo * 0.9, hi * 1.1)
        } else {
            (1e-3, 1.0)
        };
        Axes {
            x1: r.steps.max(1) as f64,
            lo,
            hi,
        }
    }
}

/// Draws the plot into `path`: each seed's curve (thin), each arm's mean,
/// the target and the legend.
fn draw_curves(path: &Path, r: &AlnBenchReport) -> PlotResult<()> {
    let axes = Axes::of(r);
    let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = loss_chart(&root, r, axes)?;
    draw_seed_curves(&mut chart, r, axes)?;
    draw_mean_curves(&mut chart, r, axes)?;
    draw_target(&mut chart, r, axes)?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// The chart on `root`: caption, axes and their mesh.
fn loss_chart<'c, 'a>(
    root: &DrawingArea<SVGBackend<'a>, Shift>,
    r: &AlnBenchReport,
    axes: Axes,
) -> PlotResult<LossChart<'c, 'a>> {
    let mut chart = ChartBuilder::on(root)
        .caption(
            format!(
                "validation loss, mean over {} seeds (thin: each seed)",
                r.seeds.len()
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..axes.x1, (axes.lo..axes.hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("val loss (log)")
        .draw()?;
    Ok(chart)
}

/// Each run's validation curve, in its arm's light colour.
fn draw_seed_curves(chart: &mut LossChart, r: &AlnBenchReport, axes: Axes) -> PlotResult<()> {
    let light = [RGBColor(170, 190, 230), RGBColor(235, 170, 170)];
    for (i, a) in r.arms.iter().enumerate() {
        for run in &a.runs {
            let pts: Vec<(f64, f64)> = run
                .val_losses
                .iter()
                .map(|&(s, v)| (s as f64, v.max(axes.lo)))
                .collect();
            chart.draw_series(LineSeries::new(pts, light[i % 2]))?;
        }
    }
    Ok(())
}

/// Each arm's mean curve (thick, in the legend).
fn draw_mean_curves(chart: &mut LossChart, r: &AlnBenchReport, axes: Axes) -> PlotResult<()> {
    let colours = [BLUE, RED];
    for (i, (name, curve)) in r.curves.iter().enumerate() {
        let c = colours[i % 2];
        let pts: Vec<(f64, f64)> = curve
            .iter()
            .map(|&(s, m, _)| (s as f64, m.max(axes.lo)))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
    }
    Ok(())
}

/// The target loss as a horizontal line, where it lies inside the loss range.
fn draw_target(chart: &mut LossChart, r: &AlnBenchReport, axes: Axes) -> PlotResult<()> {
    if r.target_loss.is_finite() && r.target_loss > axes.lo && r.target_loss < axes.hi {
        chart
            .draw_series(LineSeries::new(
                vec![(0.0, r.target_loss), (axes.x1, r.target_loss)],
                BLACK.mix(0.5),
            ))?
            .label("target")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.5)));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_to_target_is_the_first_crossing() {
        let v = [(50, 0.9), (100, 0.5), (150, 0.6), (200, 0.4)];
        assert_eq!(steps_to_target(&v, 0.55), Some(100));
        assert_eq!(steps_to_target(&v, 0.5), Some(100), "at the target counts");
        assert_eq!(steps_to_target(&v, 0.45), Some(200));
        assert_eq!(steps_to_target(&v, 0.1), None);
        assert_eq!(steps_to_target(&v, 1.0), Some(50));
        assert_eq!(steps_to_target(&[], 1.0), None);
    }

    fn run(seed: u64, vals: &[(usize, f64)], step_ms: f64, sampler_ms: f64) -> RunResult {
        RunResult {
            seed,
            order: 0,
            val_losses: vals.to_vec(),
            final_val_loss: vals.last().map(|v| v.1).unwrap_or(f64::NAN),
            steps_to_target: None,
            timed_steps: 2,
            median_step_ms: step_ms,
            median_sampler_ms: sampler_ms,
            mean_sampler_ms: sampler_ms,
            final_sampler_entropy: 0.0,
            trajectory_weight_range: None,
            val_episodes: vec![0],
            wall_s: 0.0,
            dir: PathBuf::new(),
        }
    }

    fn kinds() -> [(String, String); 2] {
        [
            ("uniform".into(), "uniform".into()),
            ("aln".into(), "aln-reweight".into()),
        ]
    }

    #[test]
    fn summary_defaults_the_target_to_uniform_final_times_factor() {
        let uni = vec![
            run(0, &[(10, 1.0), (20, 0.5)], 100.0, 0.1),
            run(1, &[(10, 1.2), (20, 0.7)], 110.0, 0.1),
        ];
        let aln = vec![
            run(0, &[(10, 0.6), (20, 0.4)], 102.0, 1.1),
            run(1, &[(10, 0.9), (20, 0.8)], 110.0, 2.1),
        ];
        let opts = vadf_runtime::trainer::TrainOptions {
            steps: 20,
            val_every: 10,
            ..Default::default()
        };
        let r = summarise(
            Path::new("c.toml"),
            &opts,
            vec![0, 1],
            2,
            None,
            [uni, aln],
            kinds(),
        );
        assert!((r.target_loss - 0.6 * DEFAULT_TARGET_FACTOR).abs() < 1e-12);
        let (u, a) = (&r.arms[0], &r.arms[1]);
        assert_eq!(u.name, "uniform");
        // uniform: seed 0 at 20 (0.5 ≤ 0.66), seed 1 never (0.7 > 0.66)
        assert_eq!(u.reached, 1);
        assert_eq!(u.steps_to_target.unwrap().mean, 20.0);
        // aln: seed 0 at 10, seed 1 never
        assert_eq!(a.runs[0].steps_to_target, Some(10));
        assert_eq!(a.runs[1].steps_to_target, None);
        let d = r.paired_final_val_diff.unwrap();
        assert!((d.mean - 0.0).abs() < 1e-12 && d.n == 2); // (-0.1 + 0.1) / 2
        assert_eq!(r.paired_steps_diff.unwrap().mean, -10.0);
        let o = &r.overhead;
        assert!((o.step_ratio.unwrap().mean - 0.01).abs() < 1e-12); // (0.02 + 0) / 2
        assert!((o.sampler_direct.unwrap().mean - (0.01 + 2.0 / 110.0) / 2.0).abs() < 1e-12);
        assert_eq!(r.curves[0].1.len(), 2);
        assert!((r.curves[1].1[0].1 - 0.75).abs() < 1e-12);
        // a given target wins
        let r2 = summarise(
            Path::new("c.toml"),
            &opts,
            vec![0, 1],
            2,
            Some(0.3),
            [r.arms[0].runs.clone(), r.arms[1].runs.clone()],
            kinds(),
        );
        assert_eq!(r2.target_loss, 0.3);
        assert_eq!(r2.arms[0].reached + r2.arms[1].reached, 0);
        assert!(r2.arms[0].steps_to_target.is_none());
        let md = r2.markdown();
        assert!(
            md.contains("not reached") && md.contains("| aln | 1 |"),
            "{md}"
        );
        assert!(r2.table().contains("0/2"));
    }

    #[test]
    fn arm_sources_differ_only_in_the_samplers() {
        let src =
            "seed = 3\n[noise]\nkind = \"ddpm\"\nnum_train_timesteps = 50\n[train]\nsteps = 9\n\
                   [train.timestep_sampler]\nkind = \"aln\"\nnum_train_timesteps = 50\n\
                   [train.episode_sampler]\nkind = \"aln-reweight\"\n";
        let (u, ku) = arm_source(src, "uniform", 7, Some(5)).unwrap();
        let (a, ka) = arm_source(src, "aln", 7, Some(5)).unwrap();
        assert_eq!(ku, ("uniform".to_string(), "uniform".to_string()));
        assert_eq!(ka, ("aln".to_string(), "aln-reweight".to_string()));
        let mut u: toml::Table = toml::from_str(&u).unwrap();
        let mut a: toml::Table = toml::from_str(&a).unwrap();
        assert_eq!(u["seed"].as_integer(), Some(7));
        assert_eq!(u["train"]["steps"].as_integer(), Some(5));
        assert_eq!(
            u["train"]["timestep_sampler"]["num_train_timesteps"].as_integer(),
            Some(50)
        );
        for t in [&mut u, &mut a] {
            let tr = t["train"].as_table_mut().unwrap();
            tr.remove("timestep_sampler");
            tr.remove("episode_sampler");
        }
        assert_eq!(u, a);
        let e = arm_source("[train]\nsteps = 3\n", "aln", 0, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("train.timestep_sampler"), "{e}");
        assert!(arm_source(src, "fancy", 0, None).is_err());
    }
}
