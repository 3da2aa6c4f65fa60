//! Inference: a trained denoiser + noise scheduler + normalisers turned into
//! action chunks.
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};
use vadf_api::rng::{seeded, Rng};
use vadf_api::{ActionChunk, Budget, Denoiser, NoiseScheduler, ObsBatch, Observation, PolicyDims};

use crate::allow::AllowList;
use crate::checkpoint::{self, Normalizers, Weights};
use crate::error::{Result, RuntimeError};
use crate::observation::{ObsBatchBuilder, ObsStep};
use crate::rng::randn;
use crate::rollout::ChunkPolicy;

/// A diffusion policy ready for inference.
pub struct Policy {
    /// The backbone (in inference mode).
    pub denoiser: Box<dyn Denoiser>,
    /// The noise scheduler used for the reverse process.
    pub noise: Box<dyn NoiseScheduler>,
    /// Observation and action normalisers (and the dims they belong to).
    pub normalizers: Normalizers,
    /// Device of the denoiser.
    pub device: Device,
    /// RNG used by [`ChunkPolicy::predict`] (seeded; `predict_chunk` takes its own).
    pub rng: Rng,
}

impl Policy {
    /// A policy from its parts.
    pub fn new(
        denoiser: Box<dyn Denoiser>,
        noise: Box<dyn NoiseScheduler>,
        normalizers: Normalizers,
        device: Device,
        seed: u64,
    ) -> Self {
        Policy {
            denoiser,
            noise,
            normalizers,
            device,
            rng: seeded(seed),
        }
    }

    /// Loads a checkpoint directory into an already-built `denoiser` (built
    /// from the checkpoint's `config.toml` by the caller): the chosen weights
    /// (EMA by default, strict names and shapes) and the normalisers. The
    /// checkpoint's dims must equal `dims` when given.
    pub fn from_checkpoint(
        dir: &Path,
        mut denoiser: Box<dyn Denoiser>,
        noise: Box<dyn NoiseScheduler>,
        weights: Weights,
        dims: Option<&PolicyDims>,
        device: Device,
        seed: u64,
    ) -> Result<Self> {
        let normalizers = checkpoint::read_normalizers(dir)?;
        if let Some(d) = dims {
            if *d != normalizers.dims {
                return Err(RuntimeError::invalid(
                    "policy",
                    format!(
                        "{}: the checkpoint was trained with dims {:?}, the config has {:?}",
                        dir.display(),
                        normalizers.dims,
                        d
                    ),
                ));
            }
        }
        checkpoint::load_weights(dir, denoiser.var_store_mut(), weights)?;
        Ok(Policy::new(denoiser, noise, normalizers, device, seed))
    }

    /// Loads a checkpoint directory on its own: rebuilds `[backbone]` and
    /// `[noise]` from its `config.toml` (with the dynamic plugins it names
    /// that `allow` allows), then [`Policy::from_checkpoint`].
    pub fn load(dir: &Path, weights: Weights, seed: u64, allow: &AllowList) -> Result<Self> {
        let text = checkpoint::read_config(dir)?;
        let mut comp = crate::Composition::from_str(&dir.join(checkpoint::files::CONFIG), &text)?;
        comp.load_plugins(allow)?;
        let reg = &comp.registry;
        let denoiser = reg.build_denoiser(
            &comp.context("backbone")?,
            comp.require("backbone", "a policy")?,
        )?;
        let noise =
            reg.build_noise_scheduler(&comp.context("noise")?, comp.require("noise", "a policy")?)?;
        Policy::from_checkpoint(
            dir,
            denoiser,
            noise,
            weights,
            Some(&comp.config.policy),
            comp.device()?,
            seed,
        )
    }

    /// Policy shapes.
    pub fn dims(&self) -> &PolicyDims {
        &self.normalizers.dims
    }

    /// The normalised `[1, n_obs_steps, ...]` observation batch of a history
    /// (oldest first; the last `n_obs_steps` are used, and a shorter history
    /// is padded at the front with its first entry, as DP's env runner does).
    pub fn obs_batch(&self, history: &[Observation]) -> Result<ObsBatch> {
        self.obs_batch_of(&[history])
    }

    /// [`Policy::obs_batch`] of several histories, one row each.
    pub fn obs_batch_of(&self, histories: &[&[Observation]]) -> Result<ObsBatch> {
        let d = self.dims();
        let no = d.n_obs_steps;
        let mut obs = ObsBatchBuilder::new(d, histories.len());
        for (r, history) in histories.iter().enumerate() {
            if history.is_empty() {
                return Err(RuntimeError::invalid(
                    "observation history",
                    "empty; give at least one observation",
                ));
            }
            let recent = &history[history.len().saturating_sub(no)..];
            let pad = no - recent.len();
            for (i, o) in std::iter::repeat_n(&recent[0], pad)
                .chain(recent)
                .enumerate()
            {
                let step = ObsStep {
                    state: &o.state,
                    image: o.image.as_ref(),
                    points: o.points.as_ref(),
                };
                let what = || match histories.len() {
                    1 => format!("observation {i}"),
                    _ => format!("row {r}, observation {i}"),
                };
                obs.push(&what, step)?;
            }
        }
        obs.finish(&self.normalizers.obs, self.device)
    }

    /// One action chunk (`horizon` rows, robot units): normalise the
    /// observations, encode once, start from seeded Gaussian noise, run the
    /// `budget.n_denoise_steps` reverse steps of the noise scheduler,
    /// unnormalise. The rollout executes rows `[n_obs_steps − 1, n_obs_steps − 1 + N_a)`.
    pub fn predict_chunk(
        &self,
        obs_history: &[Observation],
        budget: Budget,
        rng: &mut Rng,
    ) -> Result<ActionChunk> {
        let mut chunks = self.predict_chunks(
            &[obs_history],
            &[budget],
            &mut [rng],
            Grouping::ByDenoiseSteps,
        )?;
        Ok(chunks.remove(0))
    }

    /// One chunk per row (its history, budget and RNG), denoised together:
    /// each row is the chunk [`Policy::predict_chunk`] gives it (the same
    /// noise from its RNG, drawn in the same order), computed in batches
    /// as `grouping` says.
    pub fn predict_chunks(
        &self,
        histories: &[&[Observation]],
        budgets: &[Budget],
        rngs: &mut [&mut Rng],
        grouping: Grouping,
    ) -> Result<Vec<ActionChunk>> {
        let d = self.dims().clone();
        if histories.len() != budgets.len() || budgets.len() != rngs.len() {
            return Err(RuntimeError::invalid(
                "batch",
                format!(
                    "{} histories, {} budgets and {} RNGs: give one of each per row",
                    histories.len(),
                    budgets.len(),
                    rngs.len()
                ),
            ));
        }
        for budget in budgets {
            if budget.n_action_steps == 0 || budget.n_action_steps > d.max_action_steps() {
                return Err(RuntimeError::invalid(
                    "budget",
                    format!(
                        "n_action_steps {} is out of range; valid: 1 ..= horizon - n_obs_steps + 1 = {}",
                        budget.n_action_steps,
                        d.max_action_steps()
                    ),
                ));
            }
        }
        let groups: Vec<Vec<usize>> = match grouping {
            Grouping::ByDenoiseSteps => {
                let mut by: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
                for (r, b) in budgets.iter().enumerate() {
                    by.entry(b.n_denoise_steps).or_default().push(r);
                }
                by.into_values().collect()
            }
            Grouping::Longest => vec![(0..budgets.len()).collect()],
        };
        let mut out: Vec<Option<ActionChunk>> = (0..budgets.len()).map(|_| None).collect();
        for rows in groups {
            let hs: Vec<&[Observation]> = rows.iter().map(|&r| histories[r]).collect();
            let obs = self.obs_batch_of(&hs)?;
            // each row's noise from its own RNG, in predict_chunk's order:
            // the initial sample, then every step's variance noise
            let schedules: Vec<Vec<i64>> = rows
                .iter()
                .map(|&r| self.noise.timesteps(budgets[r].n_denoise_steps))
                .collect::<vadf_api::Result<_>>()?;
            let shape = [1, d.horizon as i64, d.action_dim as i64];
            let mut start = Vec::with_capacity(rows.len());
            let mut noise = Vec::with_capacity(rows.len());
            for (&r, steps) in rows.iter().zip(&schedules) {
                start.push(randn(rngs[r], &shape, self.device));
                noise.push(self.noise.needs_variance_noise().then(|| {
                    randn(
                        rngs[r],
                        &[steps.len() as i64, shape[1], shape[2]],
                        self.device,
                    )
                }));
            }
            let budgets: Vec<Budget> = rows.iter().map(|&r| budgets[r]).collect();
            let sample = tch::no_grad(|| -> Result<Tensor> {
                let cond = self.denoiser.encode(&obs, false)?;
                let sample = Tensor::cat(&start, 0);
                if schedules.iter().any(|s| *s != schedules[0]) {
                    return self.reverse_rows(&cond, sample, &schedules, &budgets, &noise);
                }
                // [steps, rows, horizon, action_dim]: one view per step
                let noise = noise
                    .into_iter()
                    .collect::<Option<Vec<Tensor>>>()
                    .map(|n| Tensor::stack(&n, 1));
                self.reverse(&cond, sample, &schedules[0], &budgets[0], noise.as_ref())
            })?;
            for (i, &r) in rows.iter().enumerate() {
                out[r] = Some(self.chunk_of(&sample.get(i as i64), budgets[i])?);
            }
        }
        Ok(out.into_iter().flatten().collect())
    }

    /// The reverse process of rows that share one schedule: the denoiser
    /// prepared once, one batched call and scheduler step per timestep.
    fn reverse(
        &self,
        cond: &Tensor,
        mut sample: Tensor,
        steps: &[i64],
        budget: &Budget,
        noise: Option<&Tensor>,
    ) -> Result<Tensor> {
        let denoiser = self.denoiser.prepare(cond, steps)?;
        for (i, &t) in steps.iter().enumerate() {
            let pred = denoiser.predict(&sample, i)?;
            let vn = noise.map(|n| n.get(i as i64));
            sample = self
                .noise
                .step(&pred, t, &sample, budget.n_denoise_steps, vn.as_ref())?;
        }
        Ok(sample)
    }

    /// The reverse process of rows with different schedules in one batch:
    /// as many denoiser calls as the longest schedule, each row at its own
    /// timestep; a row whose schedule has ended is frozen (its output unused).
    fn reverse_rows(
        &self,
        cond: &Tensor,
        mut sample: Tensor,
        schedules: &[Vec<i64>],
        budgets: &[Budget],
        noise: &[Option<Tensor>],
    ) -> Result<Tensor> {
        let longest = schedules.iter().map(Vec::len).max().unwrap_or(0);
        for i in 0..longest {
            // a finished row repeats its last timestep: its output is not used
            let ts: Vec<i64> = schedules.iter().map(|s| s[i.min(s.len() - 1)]).collect();
            let tt = Tensor::from_slice(&ts).to_device(self.device);
            let pred = self.denoiser.predict(&sample, &tt, cond, false)?;
            let mut rows = Vec::with_capacity(schedules.len());
            for (r, s) in schedules.iter().enumerate() {
                let x = sample.get(r as i64).unsqueeze(0);
                if i >= s.len() {
                    rows.push(x);
                    continue;
                }
                let p = pred.get(r as i64).unsqueeze(0);
                let vn = noise[r].as_ref().map(|n| n.get(i as i64).unsqueeze(0));
                rows.push(self.noise.step(
                    &p,
                    s[i],
                    &x,
                    budgets[r].n_denoise_steps,
                    vn.as_ref(),
                )?);
            }
            sample = Tensor::cat(&rows, 0);
        }
        Ok(sample)
    }

    /// A denoised row `[horizon, action_dim]` in robot units.
    fn chunk_of(&self, sample: &Tensor, budget: Budget) -> Result<ActionChunk> {
        let d = self.dims();
        let mut v: Vec<f32> = Vec::<f32>::try_from(
            &sample
                .to_device(Device::Cpu)
                .to_kind(Kind::Float)
                .view([-1]),
        )?;
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(RuntimeError::invalid(
                "action chunk",
                format!("the reverse process produced {} at element {i}", v[i]),
            ));
        }
        self.normalizers.action.unnormalize(&mut v);
        Ok(ActionChunk {
            actions: v.chunks(d.action_dim).map(|r| r.to_vec()).collect(),
            budget,
        })
    }
}

/// How [`Policy::predict_chunks`] batches rows whose budgets differ in N_d.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Grouping {
    /// One batch per N_d (each with the denoiser prepared for its schedule).
    #[default]
    ByDenoiseSteps,
    /// One batch of every row, for as many calls as the longest schedule,
    /// each row at its own timestep (finished rows frozen).
    Longest,
}

impl ChunkPolicy for Policy {
    fn n_obs_steps(&self) -> usize {
        self.dims().n_obs_steps
    }
    fn predict(&mut self, history: &[Observation], budget: Budget) -> Result<ActionChunk> {
        let mut rng = std::mem::replace(&mut self.rng, seeded(0));
        let r = self.predict_chunk(history, budget, &mut rng);
        self.rng = rng;
        r
    }
}
