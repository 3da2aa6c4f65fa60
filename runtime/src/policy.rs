//! Inference: a trained denoiser + noise scheduler + normalisers turned into
//! action chunks.
use std::path::Path;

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
        let d = self.dims();
        let no = d.n_obs_steps;
        if history.is_empty() {
            return Err(RuntimeError::invalid(
                "observation history",
                "empty; give at least one observation",
            ));
        }
        let recent = &history[history.len().saturating_sub(no)..];
        let pad = no - recent.len();
        let mut obs = ObsBatchBuilder::new(d, 1);
        for (i, o) in std::iter::repeat_n(&recent[0], pad)
            .chain(recent)
            .enumerate()
        {
            let step = ObsStep {
                state: &o.state,
                image: o.image.as_ref(),
                points: o.points.as_ref(),
            };
            obs.push(&|| format!("observation {i}"), step)?;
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
        let d = self.dims().clone();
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
        let steps = self.noise.timesteps(budget.n_denoise_steps)?;
        let obs = self.obs_batch(obs_history)?;
        let shape = [1, d.horizon as i64, d.action_dim as i64];
        let out = tch::no_grad(|| -> Result<Tensor> {
            let cond = self.denoiser.encode(&obs, false)?;
            let mut sample = randn(rng, &shape, self.device);
            for &t in &steps {
                let tt = Tensor::from_slice(&[t]).to_device(self.device);
                let pred = self.denoiser.predict(&sample, &tt, &cond, false)?;
                let vn = if self.noise.needs_variance_noise() {
                    Some(randn(rng, &shape, self.device))
                } else {
                    None
                };
                sample = self
                    .noise
                    .step(&pred, t, &sample, budget.n_denoise_steps, vn.as_ref())?;
            }
            Ok(sample)
        })?;
        let mut v: Vec<f32> =
            Vec::<f32>::try_from(&out.to_device(Device::Cpu).to_kind(Kind::Float).view([-1]))?;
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
