//! The generic trainer: any `Denoiser` + `NoiseScheduler` + `TimestepSampler`
//! + `EpisodeSampler` over an `EpisodeBuffer`.
//!
//! Per step: the episode sampler picks one training episode per sample, a
//! window is drawn uniformly inside it (DP's padding: `pad_before =
//! n_obs_steps − 1`, `pad_after = n_action_steps − 1`), the timestep sampler
//! draws k, Gaussian noise comes from the seeded ChaCha8 RNG (never torch's
//! global RNG, so a resumed run continues exactly), the per-sample MSE (mean
//! over horizon × action_dim, target ε or x₀ per the scheduler) is weighted by
//! the timestep sampler's loss weights and averaged, AdamW (torch's update,
//! DP's defaults) with a cosine schedule with linear warm-up takes a step,
//! EMA follows, and the unweighted per-sample losses go back to both samplers.
use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};
use vadf_api::data::{split_episodes, window_steps, windows};
use vadf_api::rng::{seeded, Rng};
use vadf_api::{
    ComponentState, Denoiser, EpisodeBuffer, EpisodeSampler, LinearNormalizer, NoiseScheduler,
    ObsBatch, PolicyDims, PredictionType, Result, TimestepSampler, TrainProgress, VadfError,
    Window,
};
use vadf_nn::optim::{Adam, AdamConfig};

use crate::checkpoint::{
    self, read_normalizers, read_trainer_state, strip_prefix, CheckpointData, Normalizers,
    TrainerState,
};
use crate::ema::{Ema, EmaOptions};

/// Training options: the `[train]` table of a run config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainOptions {
    /// Optimiser steps.
    pub steps: usize,
    /// Samples per batch (DP: 256).
    pub batch_size: usize,
    /// Peak learning rate (DP: 1e-4).
    pub lr: f64,
    /// AdamW decoupled weight decay (DP-C: 1e-6).
    pub weight_decay: f64,
    /// Which variables get weight decay: `all` (DP-C) or `matrices`
    /// (DP-T's `get_optim_groups`: variables of rank ≥ 2 except position
    /// embeddings, i.e. no decay on biases, norms, `pos_emb`).
    pub weight_decay_on: DecayOn,
    /// AdamW (β₁, β₂) (DP-C: (0.95, 0.999)).
    pub betas: [f64; 2],
    /// AdamW ε.
    pub eps: f64,
    /// Linear warm-up steps of the cosine schedule (DP: 500).
    pub warmup_steps: usize,
    /// Clip the global gradient norm to this value; none by default.
    pub grad_clip: Option<f64>,
    /// EMA of the weights.
    pub ema: EmaOptions,
    /// Fraction of episodes held out for validation (DP: 0.02).
    pub val_ratio: f64,
    /// Validation loss every this many steps (0: only at the end).
    pub val_every: usize,
    /// At most this many validation windows (a fixed, seeded subset).
    pub val_max_windows: usize,
    /// Checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: usize,
    /// Metrics line every this many steps.
    pub log_every: usize,
    /// Run seed: data split, batches, noise.
    pub seed: u64,
    /// Show a progress bar (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    /// The timestep sampler's component table; built by the config
    /// composition, not read by the trainer.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub timestep_sampler: Option<toml::Table>,
    /// The episode sampler's component table; built by the config composition.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub episode_sampler: Option<toml::Table>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            steps: 1000,
            batch_size: 256,
            lr: 1e-4,
            weight_decay: 1e-6,
            weight_decay_on: DecayOn::All,
            betas: [0.95, 0.999],
            eps: 1e-8,
            warmup_steps: 500,
            grad_clip: None,
            ema: EmaOptions::default(),
            val_ratio: 0.02,
            val_every: 100,
            val_max_windows: 2048,
            checkpoint_every: 0,
            log_every: 10,
            seed: 42,
            progress: true,
            timestep_sampler: None,
            episode_sampler: None,
        }
    }
}

/// Which variables AdamW decays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DecayOn {
    /// Every trainable variable (Diffusion Policy's U-Net setting).
    #[default]
    All,
    /// Variables of rank ≥ 2 whose name does not end in `pos_emb`
    /// (Diffusion Policy's transformer setting).
    Matrices,
}

impl DecayOn {
    /// Whether the variable `name` gets weight decay.
    pub fn applies(self, name: &str, t: &Tensor) -> bool {
        match self {
            DecayOn::All => true,
            DecayOn::Matrices => t.dim() >= 2 && !name.ends_with("pos_emb"),
        }
    }
}

impl TrainOptions {
    /// Range checks; errors name the `[train]` key.
    pub fn validate(&self) -> Result<()> {
        let bad = |k: &str, m: String| VadfError::invalid(format!("train.{k}"), m);
        if self.steps == 0 {
            return Err(bad("steps", "must be at least 1".into()));
        }
        if self.batch_size == 0 {
            return Err(bad("batch_size", "must be at least 1".into()));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(bad("lr", format!("{} must be positive", self.lr)));
        }
        if !(self.weight_decay >= 0.0) {
            return Err(bad(
                "weight_decay",
                format!("{} must be >= 0", self.weight_decay),
            ));
        }
        for (i, b) in self.betas.iter().enumerate() {
            if !(0.0..1.0).contains(b) {
                return Err(bad("betas", format!("betas[{i}] = {b} must lie in [0, 1)")));
            }
        }
        if !(0.0..1.0).contains(&self.val_ratio) {
            return Err(bad(
                "val_ratio",
                format!("{} must lie in [0, 1)", self.val_ratio),
            ));
        }
        if let Some(c) = self.grad_clip {
            if !(c > 0.0) {
                return Err(bad("grad_clip", format!("{c} must be positive")));
            }
        }
        if self.log_every == 0 {
            return Err(bad("log_every", "must be at least 1".into()));
        }
        let e = &self.ema;
        if !(0.0 <= e.min_value && e.min_value <= e.max_value && e.max_value <= 1.0) {
            return Err(bad("ema", "need 0 <= min_value <= max_value <= 1".into()));
        }
        if !(e.inv_gamma > 0.0) {
            return Err(bad("ema.inv_gamma", "must be positive".into()));
        }
        Ok(())
    }
}

/// diffusers' `get_cosine_schedule_with_warmup` (0.5 cycles) as a factor of
/// the peak lr at optimiser step `step` (0-based: the first step uses factor 0
/// when there is a warm-up, as DP's LambdaLR does).
pub fn lr_factor(step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())).max(0.0)
}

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

/// One metrics line (`metrics.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsLine {
    /// Steps done.
    pub step: usize,
    /// Mean weighted training loss over the steps since the last line.
    pub loss: f64,
    /// Validation loss, on lines where it was computed.
    pub val_loss: Option<f64>,
    /// Learning rate of the last step.
    pub lr: f64,
    /// Entropy of π(k) (nats; ln K is uniform).
    pub sampler_entropy: f64,
    /// Mean wall time per step since the last line, milliseconds.
    pub step_time_ms: f64,
}

/// What a run returns (also written as `summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    /// Steps done in total (including those before a resume).
    pub steps: usize,
    /// The step this invocation started from (0 unless resumed).
    pub start_step: usize,
    /// Weighted training loss of every step this invocation ran.
    pub losses: Vec<f32>,
    /// Mean loss of the last `log_every` steps.
    pub final_loss: f64,
    /// `(step, loss)` of every validation.
    pub val_losses: Vec<(usize, f64)>,
    /// Last validation loss.
    pub final_val_loss: Option<f64>,
    /// `(step, π(k))` snapshots over training (at most ~200).
    pub pi_history: Vec<(usize, Vec<f32>)>,
    /// Mean unweighted loss per timestep bucket: `(first k, last k, mean loss)`,
    /// from the final validation pass (training losses of the second half when
    /// there is no validation set).
    pub loss_per_bucket: Vec<(usize, usize, f64)>,
    /// Episode sampler weights at the end, one per training episode.
    pub trajectory_weights: Vec<f32>,
    /// Dataset episode index of each training episode (same order as the weights).
    pub train_episodes: Vec<usize>,
    /// Held-out episodes.
    pub val_episodes: Vec<usize>,
    /// Mean step wall time, milliseconds.
    pub mean_step_ms: f64,
    /// The last checkpoint written.
    pub last_checkpoint: Option<PathBuf>,
}

const BUCKETS: usize = 10;

/// Builds normalised `[B, n_obs, ...]` observation tensors and `[B, H, A]`
/// actions for windows of a buffer.
pub(crate) fn batch_tensors(
    data: &EpisodeBuffer,
    wins: &[Window],
    dims: &PolicyDims,
    norms: &Normalizers,
    device: Device,
) -> Result<(ObsBatch, Tensor)> {
    let (h, no, sd, ad) = (
        dims.horizon,
        dims.n_obs_steps,
        dims.state_dim,
        dims.action_dim,
    );
    let b = wins.len();
    let mut state = Vec::with_capacity(b * no * sd);
    let mut action = Vec::with_capacity(b * h * ad);
    let mut steps_all = Vec::with_capacity(b);
    for &w in wins {
        let steps = window_steps(data, w, h);
        for &t in &steps[..no] {
            state.extend_from_slice(data.state_row(t));
        }
        for &t in &steps {
            action.extend_from_slice(data.action_row(t));
        }
        steps_all.push(steps);
    }
    norms.obs.normalize(&mut state);
    norms.action.normalize(&mut action);
    let state = Tensor::from_slice(&state)
        .view([b as i64, no as i64, sd as i64])
        .to_device(device);
    let action = Tensor::from_slice(&action)
        .view([b as i64, h as i64, ad as i64])
        .to_device(device);
    let image = match (dims.image_size, &data.frames) {
        (Some([ih, iw]), Some(frames)) => {
            let mut px = Vec::with_capacity(b * no * 3 * (ih * iw) as usize);
            for steps in &steps_all {
                for &t in &steps[..no] {
                    let f = &frames[t];
                    if f.height != ih || f.width != iw {
                        return Err(VadfError::shape(
                            format!("frame of step {t}"),
                            format!("{ih}x{iw} (policy image_size)"),
                            format!("{}x{}", f.height, f.width),
                        ));
                    }
                    for c in 0..3 {
                        px.extend(f.data.iter().skip(c).step_by(3).map(|&v| v as f32 / 255.0));
                    }
                }
            }
            Some(
                Tensor::from_slice(&px)
                    .view([b as i64, no as i64, 3, ih as i64, iw as i64])
                    .to_device(device),
            )
        }
        (Some(_), None) => {
            return Err(VadfError::invalid(
                "dataset",
                "the policy uses images (image_size is set) but the dataset has no frames",
            ))
        }
        _ => None,
    };
    let points = match (dims.n_points, &data.points) {
        (Some(n), Some(clouds)) => {
            let mut v: Vec<f32> = Vec::with_capacity(b * no * n * 3);
            for steps in &steps_all {
                for &t in &steps[..no] {
                    let c = &clouds[t];
                    if c.points.len() != n {
                        return Err(VadfError::shape(
                            format!("point cloud of step {t}"),
                            format!("{n} points (policy n_points)"),
                            format!("{} points", c.points.len()),
                        ));
                    }
                    v.extend(c.points.iter().flatten());
                }
            }
            Some(
                Tensor::from_slice(&v)
                    .view([b as i64, no as i64, n as i64, 3])
                    .to_device(device),
            )
        }
        (Some(_), None) => {
            return Err(VadfError::invalid(
                "dataset",
                "the policy uses point clouds (n_points is set) but the dataset has none",
            ))
        }
        _ => None,
    };
    Ok((
        ObsBatch {
            state,
            image,
            points,
        },
        action,
    ))
}

/// Standard-normal tensor of `shape` drawn from `rng` (f32, row-major).
pub fn randn(rng: &mut Rng, shape: &[i64], device: Device) -> Tensor {
    let n: i64 = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_slice(&v).view(shape).to_device(device)
}

fn component_tensors(
    prefix: &str,
    st: ComponentState,
) -> (serde_json::Value, Vec<(String, Tensor)>) {
    let t = st
        .tensors
        .into_iter()
        .map(|(n, t)| (format!("{prefix}.{n}"), t))
        .collect();
    (st.json, t)
}

/// A training run in progress.
pub struct Trainer {
    parts: TrainParts,
    opts: TrainOptions,
    run: RunSpec,
    norms: Normalizers,
    train_eps: Vec<usize>,
    val_eps: Vec<usize>,
    windows_per_ep: Vec<Vec<Window>>,
    val_windows: Vec<Window>,
    opt: Adam,
    ema: Option<Ema>,
    rng: Rng,
    step: usize,
}

impl Trainer {
    /// Prepares a run: checks shapes, fits the normalisers on the training
    /// episodes, splits, builds windows, initialises the samplers, and when
    /// `run.resume` is set restores everything from that checkpoint.
    pub fn new(mut parts: TrainParts, opts: TrainOptions, run: RunSpec) -> Result<Self> {
        opts.validate()?;
        let d = &parts.dims;
        parts.data.validate()?;
        if parts.data.state_dim != d.state_dim || parts.data.action_dim != d.action_dim {
            return Err(VadfError::shape(
                "dataset",
                format!(
                    "state {} / action {} (policy dims)",
                    d.state_dim, d.action_dim
                ),
                format!(
                    "state {} / action {}",
                    parts.data.state_dim, parts.data.action_dim
                ),
            ));
        }
        if d.n_obs_steps == 0 || d.n_action_steps == 0 || d.n_obs_steps > d.horizon {
            return Err(VadfError::invalid(
                "policy dims",
                format!(
                    "need 1 <= n_obs_steps <= horizon and n_action_steps >= 1; got n_obs_steps {}, horizon {}, n_action_steps {}",
                    d.n_obs_steps, d.horizon, d.n_action_steps
                ),
            ));
        }
        let k = parts.noise.num_train_timesteps();
        let pk = parts.timestep_sampler.distribution().len();
        if pk != k {
            return Err(VadfError::invalid(
                "train.timestep_sampler",
                format!(
                    "the sampler covers {pk} timesteps but the noise scheduler has {k}; \
                     set its num_train_timesteps = {k}"
                ),
            ));
        }
        let n_ep = parts.data.n_episodes();
        if n_ep == 0 {
            return Err(VadfError::invalid("dataset", "no episodes"));
        }
        let (train_eps, val_eps) = split_episodes(n_ep, opts.val_ratio, opts.seed);
        let (pb, pa) = (d.n_obs_steps - 1, d.n_action_steps - 1);
        let windows_per_ep: Vec<Vec<Window>> = train_eps
            .iter()
            .map(|&e| windows(&parts.data, &[e], d.horizon, pb, pa))
            .collect();
        let mut val_windows = windows(&parts.data, &val_eps, d.horizon, pb, pa);
        if val_windows.len() > opts.val_max_windows {
            use rand::seq::SliceRandom;
            val_windows.shuffle(&mut seeded(opts.seed ^ 0x7A11_D00D));
            val_windows.truncate(opts.val_max_windows);
        }
        // normalisers from the training episodes only
        let mut st = Vec::new();
        let mut ac = Vec::new();
        for &e in &train_eps {
            for t in parts.data.episode_range(e) {
                st.extend_from_slice(parts.data.state_row(t));
                ac.extend_from_slice(parts.data.action_row(t));
            }
        }
        let norms = Normalizers {
            obs: LinearNormalizer::fit_limits(&st, d.state_dim)?,
            action: LinearNormalizer::fit_limits(&ac, d.action_dim)?,
            dims: d.clone(),
        };
        let counts: Vec<usize> = windows_per_ep.iter().map(|w| w.len()).collect();
        parts.episode_sampler.init(&counts)?;
        let decay_on = opts.weight_decay_on;
        let opt = Adam::with_decay_filter(
            parts.denoiser.var_store(),
            AdamConfig {
                lr: opts.lr,
                beta1: opts.betas[0],
                beta2: opts.betas[1],
                eps: opts.eps,
                weight_decay: opts.weight_decay,
            },
            move |n, t| decay_on.applies(n, t),
        );
        let ema = opts
            .ema
            .enabled
            .then(|| Ema::new(parts.denoiser.var_store(), opts.ema));
        let mut tr = Trainer {
            rng: seeded(opts.seed),
            parts,
            opts,
            run,
            norms,
            train_eps,
            val_eps,
            windows_per_ep,
            val_windows,
            opt,
            ema,
            step: 0,
        };
        if let Some(dir) = tr.run.resume.clone() {
            tr.restore(&dir)?;
        }
        Ok(tr)
    }

    fn restore(&mut self, dir: &Path) -> Result<()> {
        let ck = read_normalizers(dir)?;
        if ck.dims != self.norms.dims {
            return Err(VadfError::invalid(
                "resume",
                format!(
                    "{}: the checkpoint's policy dims {:?} differ from this run's {:?}",
                    dir.display(),
                    ck.dims,
                    self.norms.dims
                ),
            ));
        }
        if ck != self.norms {
            return Err(VadfError::invalid(
                "resume",
                format!(
                    "{}: the checkpoint's normalisers differ from the ones fitted on this \
                     run's training data; resume needs the same dataset, val_ratio and seed",
                    dir.display()
                ),
            ));
        }
        let (state, tensors) = read_trainer_state(dir)?;
        if state.n_train_episodes != self.train_eps.len() || state.seed != self.opts.seed {
            return Err(VadfError::invalid(
                "resume",
                format!(
                    "{}: trained on {} episodes with seed {}, this run has {} with seed {}",
                    dir.display(),
                    state.n_train_episodes,
                    state.seed,
                    self.train_eps.len(),
                    self.opts.seed
                ),
            ));
        }
        checkpoint::load_weights(
            dir,
            self.parts.denoiser.var_store_mut(),
            checkpoint::Weights::Model,
        )?;
        // the optimiser holds shallow copies of the variables, so it sees the loaded weights
        let opt_t = strip_prefix(&tensors, "optimizer");
        self.opt
            .load_state(state.optimizer_step, &opt_t, "")
            .map_err(VadfError::from)?;
        match (&mut self.ema, state.ema_step) {
            (Some(ema), Some(s)) => {
                let t = checkpoint::read_tensors(&dir.join(checkpoint::files::EMA))?;
                ema.load(s, &t)?;
            }
            (None, None) => {}
            (Some(_), None) => {
                return Err(VadfError::invalid(
                    "resume",
                    "the checkpoint was trained without EMA but this run enables it (train.ema.enabled)",
                ))
            }
            (None, Some(_)) => {
                return Err(VadfError::invalid(
                    "resume",
                    "the checkpoint was trained with EMA but this run disables it (train.ema.enabled)",
                ))
            }
        }
        self.parts.timestep_sampler.load_state(&ComponentState {
            json: state.timestep_sampler.clone(),
            tensors: strip_prefix(&tensors, "timestep_sampler"),
        })?;
        self.parts.episode_sampler.load_state(&ComponentState {
            json: state.episode_sampler.clone(),
            tensors: strip_prefix(&tensors, "episode_sampler"),
        })?;
        self.rng = state.rng;
        self.step = state.step;
        if state.total_steps != self.opts.steps {
            tracing::warn!(
                "resuming a run planned for {} steps with steps = {}: the lr schedule and \
                 annealing follow the new total",
                state.total_steps,
                self.opts.steps
            );
        }
        Ok(())
    }

    /// The fitted normalisers.
    pub fn normalizers(&self) -> &Normalizers {
        &self.norms
    }

    /// Steps done.
    pub fn step(&self) -> usize {
        self.step
    }

    /// The components (e.g. the trained denoiser after [`Trainer::run`]).
    pub fn into_parts(self) -> TrainParts {
        self.parts
    }

    /// One optimiser step; returns (weighted loss, per-sample losses, timesteps, lr).
    fn train_step(&mut self) -> Result<(f64, Vec<f32>, Vec<i64>, f64)> {
        let b = self.opts.batch_size;
        let progress = TrainProgress {
            step: self.step,
            total_steps: self.opts.steps,
        };
        let ts = self.parts.timestep_sampler.sample(b, &mut self.rng)?;
        let eps = self.parts.episode_sampler.sample(b, &mut self.rng)?;
        let mut wins = Vec::with_capacity(b);
        for &e in &eps {
            let ws = self.windows_per_ep.get(e).ok_or_else(|| {
                VadfError::invalid(
                    "episode sampler",
                    format!("drew episode {e} of {}", self.windows_per_ep.len()),
                )
            })?;
            if ws.is_empty() {
                return Err(VadfError::invalid(
                    "episode sampler",
                    format!("drew training episode {e}, which has no windows"),
                ));
            }
            wins.push(ws[self.rng.random_range(0..ws.len())]);
        }
        let d = &self.parts.dims;
        let dev = self.parts.device;
        let (obs, action) = batch_tensors(&self.parts.data, &wins, d, &self.norms, dev)?;
        let noise = randn(
            &mut self.rng,
            &[b as i64, d.horizon as i64, d.action_dim as i64],
            dev,
        );
        let weights = self.parts.timestep_sampler.loss_weights(&ts);
        let t = Tensor::from_slice(&ts).to_device(dev);
        let noisy = self.parts.noise.add_noise(&action, &noise, &t)?;
        let cond = self.parts.denoiser.encode(&obs, true)?;
        let pred = self.parts.denoiser.predict(&noisy, &t, &cond, true)?;
        if pred.size() != noisy.size() {
            return Err(VadfError::shape(
                "denoiser output",
                format!("{:?} (like the noisy sample)", noisy.size()),
                format!("{:?}", pred.size()),
            ));
        }
        let target = match self.parts.noise.prediction_type() {
            PredictionType::Epsilon => noise,
            PredictionType::Sample => action,
        };
        let per = (pred - target)
            .square()
            .mean_dim(&[1i64, 2][..], false, Kind::Float);
        let w = Tensor::from_slice(&weights).to_device(dev);
        let loss = (&per * w).mean(Kind::Float);
        let lv = loss.double_value(&[]);
        if !lv.is_finite() {
            return Err(VadfError::invalid(
                "training loss",
                format!(
                    "{lv} at step {}; lower train.lr or set train.grad_clip",
                    self.step
                ),
            ));
        }
        let lr = self.opts.lr * lr_factor(self.step, self.opts.warmup_steps, self.opts.steps);
        self.opt.set_lr(lr);
        self.opt.zero_grad();
        loss.f_backward()?;
        if let Some(c) = self.opts.grad_clip {
            self.opt.clip_grad_norm(c);
        }
        self.opt.step();
        if let Some(ema) = &mut self.ema {
            ema.update(self.parts.denoiser.var_store())?;
        }
        let per_v: Vec<f32> = Vec::<f32>::try_from(&per.detach().to_device(Device::Cpu))?;
        self.parts.timestep_sampler.update(&ts, &per_v, progress)?;
        self.parts.episode_sampler.update(&eps, &per_v, progress)?;
        self.step += 1;
        Ok((lv, per_v, ts, lr))
    }

    /// Validation loss over the held-out windows with fixed timesteps and
    /// noise (the same every call), uniform k; also per-sample `(k, loss)`.
    /// `None` without validation episodes.
    pub fn validate(&self) -> Result<Option<(f64, Vec<(i64, f32)>)>> {
        if self.val_windows.is_empty() {
            return Ok(None);
        }
        let d = &self.parts.dims;
        let dev = self.parts.device;
        let k = self.parts.noise.num_train_timesteps();
        let mut rng = seeded(self.opts.seed ^ 0x5A17_0BAD);
        let mut pairs = Vec::with_capacity(self.val_windows.len());
        tch::no_grad(|| -> Result<()> {
            for chunk in self.val_windows.chunks(self.opts.batch_size) {
                let b = chunk.len();
                let ts: Vec<i64> = (0..b).map(|_| rng.random_range(0..k) as i64).collect();
                let noise = randn(
                    &mut rng,
                    &[b as i64, d.horizon as i64, d.action_dim as i64],
                    dev,
                );
                let (obs, action) = batch_tensors(&self.parts.data, chunk, d, &self.norms, dev)?;
                let t = Tensor::from_slice(&ts).to_device(dev);
                let noisy = self.parts.noise.add_noise(&action, &noise, &t)?;
                let cond = self.parts.denoiser.encode(&obs, false)?;
                let pred = self.parts.denoiser.predict(&noisy, &t, &cond, false)?;
                let target = match self.parts.noise.prediction_type() {
                    PredictionType::Epsilon => noise,
                    PredictionType::Sample => action,
                };
                let per = (pred - target)
                    .square()
                    .mean_dim(&[1i64, 2][..], false, Kind::Float)
                    .to_device(Device::Cpu);
                let v: Vec<f32> = Vec::<f32>::try_from(&per)?;
                pairs.extend(ts.into_iter().zip(v));
            }
            Ok(())
        })?;
        let mean = pairs.iter().map(|p| p.1 as f64).sum::<f64>() / pairs.len() as f64;
        Ok(Some((mean, pairs)))
    }

    /// Writes a checkpoint of the current state to `dir`.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<()> {
        let mut tensors = self.opt.state_tensors("optimizer.");
        let (ts_json, ts_t) = component_tensors(
            "timestep_sampler",
            self.parts.timestep_sampler.save_state()?,
        );
        let (ep_json, ep_t) =
            component_tensors("episode_sampler", self.parts.episode_sampler.save_state()?);
        tensors.extend(ts_t);
        tensors.extend(ep_t);
        let state = TrainerState {
            step: self.step,
            total_steps: self.opts.steps,
            seed: self.opts.seed,
            rng: self.rng.clone(),
            optimizer_step: self.opt.step_count(),
            ema_step: self.ema.as_ref().map(|e| e.step_count()),
            timestep_sampler: ts_json,
            episode_sampler: ep_json,
            n_train_episodes: self.train_eps.len(),
        };
        checkpoint::write_checkpoint(
            dir,
            &CheckpointData {
                model: self.parts.denoiser.var_store(),
                ema: self.ema.as_ref().map(|e| e.tensors()),
                normalizers: &self.norms,
                config: &self.run.config_toml,
                trainer: Some((state, tensors)),
            },
        )
    }

    /// Runs to `opts.steps`: logs, validates, checkpoints, writes
    /// `metrics.jsonl` (on resume, lines after the checkpoint's step are
    /// dropped and the new ones appended), `summary.json` and the plots
    /// (`loss.svg`, `pi_heatmap.svg`, `loss_per_timestep.svg`,
    /// `trajectory_weights.svg`, see [`crate::plots`]).
    pub fn run(&mut self) -> Result<TrainSummary> {
        let run_dir = self.run.run_dir.clone();
        fs::create_dir_all(&run_dir).map_err(|e| VadfError::io(&run_dir, e))?;
        let mpath = run_dir.join("metrics.jsonl");
        if mpath.is_file() {
            // a resumed run replaces what the interrupted one logged after its checkpoint
            let text = fs::read_to_string(&mpath).map_err(|e| VadfError::io(&mpath, e))?;
            let kept: String = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<MetricsLine>(l)
                        .map(|m| m.step <= self.step)
                        .unwrap_or(false)
                })
                .map(|l| format!("{l}\n"))
                .collect();
            fs::write(&mpath, kept).map_err(|e| VadfError::io(&mpath, e))?;
        }
        let mut metrics = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&mpath)
            .map_err(|e| VadfError::io(&mpath, e))?;
        let ck_root = run_dir.join("checkpoints");
        let total = self.opts.steps;
        let start = self.step;
        let bar = if self.opts.progress {
            indicatif::ProgressBar::new(total as u64)
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {per_sec} {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_position(start as u64);
        let k = self.parts.noise.num_train_timesteps();
        let snap_every = self.opts.log_every.max(total / 200).max(1);
        let mut losses = Vec::with_capacity(total.saturating_sub(start));
        let mut val_losses = Vec::new();
        let mut pi_history = vec![(self.step, self.parts.timestep_sampler.distribution())];
        let mut last_val: Option<(f64, Vec<(i64, f32)>)> = None;
        let mut bucket_sum = vec![0f64; BUCKETS];
        let mut bucket_n = vec![0usize; BUCKETS];
        let bucket_of = |t: i64| ((t as usize) * BUCKETS / k).min(BUCKETS - 1);
        let (mut win_loss, mut win_time, mut win_n) = (0f64, 0f64, 0usize);
        let mut total_time = 0f64;
        let mut last_ck = None;
        let mut lr = 0.0;
        while self.step < total {
            let t0 = Instant::now();
            let (lv, per, ts, lr_now) = self.train_step()?;
            let dt = t0.elapsed().as_secs_f64() * 1e3;
            lr = lr_now;
            total_time += dt;
            losses.push(lv as f32);
            if self.step * 2 > total {
                for (&t, &l) in ts.iter().zip(&per) {
                    bucket_sum[bucket_of(t)] += l as f64;
                    bucket_n[bucket_of(t)] += 1;
                }
            }
            win_loss += lv;
            win_time += dt;
            win_n += 1;
            let s = self.step;
            let do_val = (self.opts.val_every > 0 && s % self.opts.val_every == 0) || s == total;
            let val = if do_val { self.validate()? } else { None };
            if let Some((v, _)) = &val {
                val_losses.push((s, *v));
            }
            if s % snap_every == 0 || s == total {
                pi_history.push((s, self.parts.timestep_sampler.distribution()));
            }
            if s % self.opts.log_every == 0 || s == total || val.is_some() {
                let line = MetricsLine {
                    step: s,
                    loss: win_loss / win_n.max(1) as f64,
                    val_loss: val.as_ref().map(|v| v.0),
                    lr,
                    sampler_entropy: vadf_aln::timestep::distribution_entropy(
                        &self.parts.timestep_sampler.distribution(),
                    ),
                    step_time_ms: win_time / win_n.max(1) as f64,
                };
                let js = serde_json::to_string(&line)
                    .map_err(|e| VadfError::invalid("metrics", e.to_string()))?;
                writeln!(metrics, "{js}").map_err(|e| VadfError::io(&mpath, e))?;
                bar.set_message(format!(
                    "loss {:.4}{}",
                    line.loss,
                    line.val_loss
                        .map(|v| format!(" val {v:.4}"))
                        .unwrap_or_default()
                ));
                (win_loss, win_time, win_n) = (0.0, 0.0, 0);
            }
            if val.is_some() {
                last_val = val;
            }
            if self.opts.checkpoint_every > 0 && s % self.opts.checkpoint_every == 0 && s < total {
                let dir = ck_root.join(format!("step_{s:08}"));
                self.save_checkpoint(&dir)?;
                last_ck = Some(dir);
            }
            bar.set_position(s as u64);
        }
        bar.finish_and_clear();
        if self.step == total && (last_ck.is_none() || start < total) {
            let dir = ck_root.join("last");
            self.save_checkpoint(&dir)?;
            last_ck = Some(dir);
        }
        if last_val.is_none() && !self.val_windows.is_empty() {
            last_val = self.validate()?;
        }
        let loss_per_bucket = match &last_val {
            Some((_, pairs)) => {
                let mut s = vec![0f64; BUCKETS];
                let mut n = vec![0usize; BUCKETS];
                for &(t, l) in pairs {
                    s[bucket_of(t)] += l as f64;
                    n[bucket_of(t)] += 1;
                }
                (s, n)
            }
            None => (bucket_sum, bucket_n),
        };
        let loss_per_bucket = (0..BUCKETS)
            .filter(|&i| loss_per_bucket.1[i] > 0)
            .map(|i| {
                let lo = (i * k).div_ceil(BUCKETS);
                let hi = ((i + 1) * k).div_ceil(BUCKETS).saturating_sub(1);
                (lo, hi, loss_per_bucket.0[i] / loss_per_bucket.1[i] as f64)
            })
            .collect();
        let tail = self.opts.log_every.min(losses.len()).max(1);
        let final_loss = if losses.is_empty() {
            f64::NAN
        } else {
            losses[losses.len() - tail..]
                .iter()
                .map(|&x| x as f64)
                .sum::<f64>()
                / tail as f64
        };
        let summary = TrainSummary {
            steps: self.step,
            start_step: start,
            final_loss,
            final_val_loss: last_val.as_ref().map(|v| v.0),
            mean_step_ms: total_time / losses.len().max(1) as f64,
            losses,
            val_losses,
            pi_history,
            loss_per_bucket,
            trajectory_weights: self.parts.episode_sampler.weights(),
            train_episodes: self.train_eps.clone(),
            val_episodes: self.val_eps.clone(),
            last_checkpoint: last_ck,
        };
        let spath = run_dir.join("summary.json");
        let js = serde_json::to_string_pretty(&summary)
            .map_err(|e| VadfError::invalid("summary", e.to_string()))?;
        fs::write(&spath, js).map_err(|e| VadfError::io(&spath, e))?;
        let _ = lr;
        if let Err(e) = crate::plots::write_plots(&run_dir, &summary) {
            // a plot must never cost a finished training run
            tracing::warn!(error = %e, "could not write the training plots");
        }
        Ok(summary)
    }
}

/// Trains `parts` with `opts`, writing into `run.run_dir`; returns the summary
/// and the trained components (the denoiser holds the final raw weights).
pub fn train(
    parts: TrainParts,
    opts: TrainOptions,
    run: RunSpec,
) -> Result<(TrainSummary, TrainParts)> {
    let mut t = Trainer::new(parts, opts, run)?;
    let s = t.run()?;
    Ok((s, t.into_parts()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lr_schedule_matches_diffusers() {
        assert_eq!(lr_factor(0, 10, 110), 0.0);
        assert!((lr_factor(5, 10, 110) - 0.5).abs() < 1e-12);
        assert!((lr_factor(10, 10, 110) - 1.0).abs() < 1e-12);
        assert!((lr_factor(60, 10, 110) - 0.5).abs() < 1e-12);
        assert!(lr_factor(110, 10, 110).abs() < 1e-12);
        assert_eq!(lr_factor(0, 0, 10), 1.0);
    }

    #[test]
    fn options_parse_from_toml_and_reject_unknown_keys() {
        let o: TrainOptions = toml::from_str(
            "steps = 5\nbatch_size = 4\ngrad_clip = 1.0\n[ema]\npower = 0.5\n[timestep_sampler]\nkind = \"aln\"\n",
        )
        .unwrap();
        assert_eq!(o.steps, 5);
        assert_eq!(o.ema.power, 0.5);
        assert_eq!(o.ema.max_value, 0.9999);
        assert_eq!(o.lr, 1e-4);
        assert_eq!(o.betas, [0.95, 0.999]);
        assert_eq!(o.weight_decay_on, DecayOn::All);
        let t: TrainOptions = toml::from_str("weight_decay_on = \"matrices\"").unwrap();
        assert_eq!(t.weight_decay_on, DecayOn::Matrices);
        let z = Tensor::zeros([3, 4], (Kind::Float, Device::Cpu));
        assert!(DecayOn::Matrices.applies("decoder.layers.0.linear1.weight", &z));
        assert!(!DecayOn::Matrices.applies("pos_emb", &z.unsqueeze(0)));
        assert!(!DecayOn::Matrices.applies("ln_f.weight", &z.get(0)));
        o.validate().unwrap();
        let e = toml::from_str::<TrainOptions>("stepz = 5")
            .unwrap_err()
            .to_string();
        assert!(e.contains("stepz"), "{e}");
        let bad = TrainOptions {
            val_ratio: 1.5,
            ..Default::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("val_ratio"));
    }
}
