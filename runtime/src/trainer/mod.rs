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
//!
//! Data parallel ([`Trainer::in_group`], a c10d Gloo group, e.g. under
//! torchrun): every rank draws the same global batch from the same seeded
//! RNG (timesteps, episodes, windows, noise), assembles and runs only its
//! equal share of it, and gradients are averaged across ranks before
//! clipping and the optimiser step; the per-sample losses of all ranks are
//! gathered before the samplers' update, so every rank holds the same π and
//! episode weights, and a run with global batch B on W ranks takes the same
//! steps as one process with batch B. Rank 0 alone writes files.
//!
//! Files: [`options`] (`[train]`), `batch` (batch assembly and the loss),
//! `state` (checkpoint save and resume), `run_loop` (the loop, logs,
//! summary), [`summary`] (what a run reports).
use rand::Rng as _;
use tch::{Device, Kind, Tensor};
use vadf_api::rng::{seeded, Rng};
use vadf_api::{EpisodeBuffer, PolicyDims, TrainProgress};
use vadf_dist::{ProcessGroup, ReduceOp};
use vadf_nn::optim::{Adam, AdamConfig};

use crate::checkpoint::Normalizers;
use crate::data::{split_episodes, windows, LinearNormalizer, Window};
use crate::ema::Ema;
use crate::error::{Result, RuntimeError};

mod batch;
pub mod options;
mod parts;
mod run_loop;
mod state;
pub mod summary;

pub use options::{lr_factor, DecayOn, TrainOptions};
pub use parts::{outputs, RunSpec, TrainParts};
pub use summary::{LabelWeights, MetricsLine, TrainSummary};

/// One training step's outcome.
#[derive(Debug, Clone)]
pub struct StepResult {
    /// Weighted mean loss.
    pub loss: f64,
    /// Unweighted per-sample losses.
    pub per_sample: Vec<f32>,
    /// The timesteps drawn.
    pub timesteps: Vec<i64>,
    /// Learning rate used.
    pub lr: f64,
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
    /// The data-parallel group (none: one process).
    group: Option<ProcessGroup>,
}

/// Training episodes, held-out episodes, windows per training episode and
/// the (capped, seeded) validation windows.
type Split = (Vec<usize>, Vec<usize>, Vec<Vec<Window>>, Vec<Window>);

fn check_parts(parts: &TrainParts) -> Result<()> {
    let d = &parts.dims;
    parts.data.validate()?;
    if !d.takes_source_state(parts.data.state_dim) || parts.data.action_dim != d.action_dim {
        return Err(RuntimeError::shape(
            "dataset",
            format!(
                "state of {} / action {} (policy dims)",
                d.source_state_needs(),
                d.action_dim
            ),
            format!(
                "state {} / action {}",
                parts.data.state_dim, parts.data.action_dim
            ),
        ));
    }
    if d.n_obs_steps == 0 || d.n_action_steps == 0 || d.n_obs_steps > d.horizon {
        return Err(RuntimeError::invalid(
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
        return Err(RuntimeError::invalid(
            "train.timestep_sampler",
            format!(
                "the sampler covers {pk} timesteps but the noise scheduler has {k}; \
                 set its num_train_timesteps = {k}"
            ),
        ));
    }
    if parts.data.n_episodes() == 0 {
        return Err(RuntimeError::invalid("dataset", "no episodes"));
    }
    Ok(())
}

fn split(parts: &TrainParts, opts: &TrainOptions) -> Split {
    let d = &parts.dims;
    let (train_eps, val_eps) = split_episodes(parts.data.n_episodes(), opts.val_ratio, opts.seed);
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
    (train_eps, val_eps, windows_per_ep, val_windows)
}

/// Normalisers fitted on the training episodes only.
fn fit_normalizers(
    data: &EpisodeBuffer,
    train_eps: &[usize],
    d: &PolicyDims,
) -> Result<Normalizers> {
    let mut st = Vec::new();
    let mut ac = Vec::new();
    for &e in train_eps {
        for t in data.episode_range(e) {
            d.push_policy_state(data.state_row(t), &mut st);
            ac.extend_from_slice(data.action_row(t));
        }
    }
    Ok(Normalizers {
        obs: LinearNormalizer::fit_limits(&st, d.state_dim)?,
        action: LinearNormalizer::fit_limits(&ac, d.action_dim)?,
        dims: d.clone(),
    })
}

impl Trainer {
    /// Prepares a run: checks shapes, fits the normalisers on the training
    /// episodes, splits, builds windows, initialises the samplers, and when
    /// `run.resume` is set restores everything from that checkpoint.
    pub fn new(mut parts: TrainParts, opts: TrainOptions, run: RunSpec) -> Result<Self> {
        opts.validate()?;
        check_parts(&parts)?;
        let (train_eps, val_eps, windows_per_ep, val_windows) = split(&parts, &opts);
        let norms = fit_normalizers(&parts.data, &train_eps, &parts.dims)?;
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
            group: None,
        };
        if let Some(dir) = tr.run.resume.clone() {
            tr.restore(&dir)?;
        }
        Ok(tr)
    }

    /// Joins a data-parallel group: checks that the global batch splits
    /// evenly, then gives every rank rank 0's parameters (and, training from
    /// scratch, an EMA of them).
    pub fn in_group(mut self, group: ProcessGroup) -> Result<Self> {
        let (b, w) = (self.opts.batch_size, group.world_size());
        if b % w != 0 {
            return Err(RuntimeError::invalid(
                "train.batch_size",
                format!(
                    "{b} is not a multiple of the world size {w}: each rank takes an equal \
                     share of the global batch; set it to a multiple of {w}"
                ),
            ));
        }
        let mut params = named_variables(self.parts.denoiser.var_store());
        tch::no_grad(|| group.broadcast(&mut params, 0))?;
        if self.run.resume.is_none() && self.opts.ema.enabled {
            self.ema = Some(Ema::new(self.parts.denoiser.var_store(), self.opts.ema));
        }
        self.group = Some(group);
        Ok(self)
    }

    /// This process's rank (0 without a group).
    pub fn rank(&self) -> usize {
        self.group.as_ref().map_or(0, |g| g.rank())
    }

    /// Ranks training together (1 without a group).
    pub fn world_size(&self) -> usize {
        self.group.as_ref().map_or(1, |g| g.world_size())
    }

    /// This rank's share `[lo, hi)` of a global batch of `b`.
    fn share(&self, b: usize) -> (usize, usize) {
        let (r, w) = (self.rank(), self.world_size());
        (r * b / w, (r + 1) * b / w)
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

    /// One window per drawn episode, uniform inside it.
    fn draw_windows(&mut self, eps: &[usize]) -> Result<Vec<Window>> {
        let mut wins = Vec::with_capacity(eps.len());
        for &e in eps {
            let ws = self.windows_per_ep.get(e).ok_or_else(|| {
                RuntimeError::invalid(
                    "episode sampler",
                    format!("drew episode {e} of {}", self.windows_per_ep.len()),
                )
            })?;
            if ws.is_empty() {
                return Err(RuntimeError::invalid(
                    "episode sampler",
                    format!("drew training episode {e}, which has no windows"),
                ));
            }
            wins.push(ws[self.rng.random_range(0..ws.len())]);
        }
        Ok(wins)
    }

    /// One optimiser step: draw a batch, loss, backward, clip, Adam, EMA,
    /// the samplers' update (what [`Trainer::run`] does per step, without
    /// logging or checkpoints; `vadf bench train` times it).
    pub fn train_step(&mut self) -> Result<StepResult> {
        let b = self.opts.batch_size;
        let progress = TrainProgress {
            step: self.step,
            total_steps: self.opts.steps,
        };
        // The global batch, drawn alike on every rank; this rank runs [lo, hi).
        let ts = self.parts.timestep_sampler.sample(b, &mut self.rng)?;
        let eps = self.parts.episode_sampler.sample(b, &mut self.rng)?;
        let wins = self.draw_windows(&eps)?;
        let dev = self.parts.device;
        let model = batch::LossModel::of(&self.parts);
        let noise = model.noise(b, &mut self.rng);
        let (lo, hi) = self.share(b);
        let (obs, action) = batch::batch_tensors(
            &self.parts.data,
            &wins[lo..hi],
            &self.parts.dims,
            &self.norms,
            dev,
        )?;
        let noise = noise.narrow(0, lo as i64, (hi - lo) as i64);
        let per = model.per_sample_loss(&obs, action, &ts[lo..hi], noise, true)?;
        let weights = self.parts.timestep_sampler.loss_weights(&ts[lo..hi]);
        let w = Tensor::from_slice(&weights).to_device(dev);
        let loss = (&per * w).mean(Kind::Float);
        self.opt.zero_grad();
        loss.f_backward()?;
        let lv = match &self.group {
            None => loss.double_value(&[]),
            // Equal shares: the mean of the ranks' means is the global mean,
            // and of their gradients the global batch's gradient.
            Some(g) => {
                let mut ts = grads(self.parts.denoiser.var_store());
                ts.push(loss.detach().reshape([1]));
                g.all_reduce(&mut ts, ReduceOp::Avg)?;
                ts[ts.len() - 1].double_value(&[0])
            }
        };
        if !lv.is_finite() {
            return Err(RuntimeError::invalid(
                "training loss",
                format!(
                    "{lv} at step {}; lower train.lr or set train.grad_clip",
                    self.step
                ),
            ));
        }
        let lr = self.opts.lr * lr_factor(self.step, self.opts.warmup_steps, self.opts.steps);
        self.opt.set_lr(lr);
        if let Some(c) = self.opts.grad_clip {
            // not logged: reading the norm would wait for the device
            let _ = self.opt.clip_grad_norm(c);
        }
        self.opt.step();
        if let Some(ema) = &mut self.ema {
            ema.update(self.parts.denoiser.var_store())?;
        }
        let per = per.detach().to_device(Device::Cpu);
        // Every rank's share, in rank order: the global batch's losses.
        let per = match &self.group {
            None => per,
            Some(g) => Tensor::cat(&g.all_gather(&per)?, 0),
        };
        let per_v: Vec<f32> = Vec::<f32>::try_from(&per)?;
        self.parts.timestep_sampler.update(&ts, &per_v, progress)?;
        self.parts
            .episode_sampler
            .update(&eps, &ts, &per_v, progress)?;
        self.step += 1;
        Ok(StepResult {
            loss: lv,
            per_sample: per_v,
            timesteps: ts,
            lr,
        })
    }

    /// Validation loss over the held-out windows with fixed timesteps and
    /// noise (the same every call), uniform k; also per-sample `(k, loss)`.
    /// `None` without validation episodes.
    pub fn validate(&self) -> Result<Option<(f64, Vec<(i64, f32)>)>> {
        if self.val_windows.is_empty() {
            return Ok(None);
        }
        let dev = self.parts.device;
        let k = self.parts.noise.num_train_timesteps();
        let mut rng = seeded(self.opts.seed ^ 0x5A17_0BAD);
        let mut pairs = Vec::with_capacity(self.val_windows.len());
        let model = batch::LossModel::of(&self.parts);
        tch::no_grad(|| -> Result<()> {
            for chunk in self.val_windows.chunks(self.opts.batch_size) {
                let ts: Vec<i64> = (0..chunk.len())
                    .map(|_| rng.random_range(0..k) as i64)
                    .collect();
                let (obs, action) = batch::batch_tensors(
                    &self.parts.data,
                    chunk,
                    &self.parts.dims,
                    &self.norms,
                    dev,
                )?;
                let noise = model.noise(ts.len(), &mut rng);
                let per = model.per_sample_loss(&obs, action, &ts, noise, false)?;
                let v: Vec<f32> = Vec::<f32>::try_from(&per.to_device(Device::Cpu))?;
                pairs.extend(ts.into_iter().zip(v));
            }
            Ok(())
        })?;
        let mean = pairs.iter().map(|p| p.1 as f64).sum::<f64>() / pairs.len() as f64;
        Ok(Some((mean, pairs)))
    }
}

/// The variables by name, in name order (the same on every rank).
fn named_variables(vs: &tch::nn::VarStore) -> Vec<Tensor> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v.into_iter().map(|p| p.1).collect()
}

/// The gradients of the trainable variables that have one, in name order.
fn grads(vs: &tch::nn::VarStore) -> Vec<Tensor> {
    named_variables(vs)
        .iter()
        .filter(|t| t.requires_grad())
        .map(|t| t.grad())
        .filter(|g| g.defined())
        .collect()
}

/// Trains `parts` with `opts`, writing into `run.run_dir`; returns the summary
/// and the trained components (the denoiser holds the final raw weights).
pub fn train(
    parts: TrainParts,
    opts: TrainOptions,
    run: RunSpec,
) -> Result<(TrainSummary, TrainParts)> {
    train_in(parts, opts, run, None)
}

/// [`train`], data parallel in `group` when given (rank 0 writes the files).
pub fn train_in(
    parts: TrainParts,
    opts: TrainOptions,
    run: RunSpec,
    group: Option<ProcessGroup>,
) -> Result<(TrainSummary, TrainParts)> {
    let mut t = Trainer::new(parts, opts, run)?;
    if let Some(g) = group {
        t = t.in_group(g)?;
    }
    let s = t.run()?;
    Ok((s, t.into_parts()))
}
