//! Inference: a trained denoiser + noise scheduler + normalisers turned into
//! action chunks.
use std::path::Path;

use tch::{Device, Kind, Tensor};
use vadf_api::rng::{seeded, Rng};
use vadf_api::{
    ActionChunk, Budget, Denoiser, NoiseScheduler, ObsBatch, Observation, PolicyDims, Result,
    VadfError,
};

use crate::checkpoint::{self, Normalizers, Weights};
use crate::rollout::ChunkPolicy;
use crate::trainer::randn;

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
                return Err(VadfError::invalid(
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
    /// `[noise]` from its `config.toml` (dynamic plugins it names included),
    /// then [`Policy::from_checkpoint`].
    pub fn load(dir: &Path, weights: Weights, seed: u64) -> Result<Self> {
        let text = checkpoint::read_config(dir)?;
        let comp = crate::Composition::from_str(&dir.join(checkpoint::files::CONFIG), &text)?;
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
            return Err(VadfError::invalid(
                "observation history",
                "empty; give at least one observation",
            ));
        }
        let mut window: Vec<&Observation> = history.iter().rev().take(no).collect();
        window.reverse();
        while window.len() < no {
            window.insert(0, window[0]);
        }
        let mut state = Vec::with_capacity(no * d.state_dim);
        for (i, o) in window.iter().enumerate() {
            if o.state.len() != d.state_dim {
                return Err(VadfError::shape(
                    format!("observation {i} state"),
                    format!("[{}]", d.state_dim),
                    format!("[{}]", o.state.len()),
                ));
            }
            if let Some(j) = o.state.iter().position(|v| !v.is_finite()) {
                return Err(VadfError::invalid(
                    "observation",
                    format!("state[{j}] of observation {i} is {}", o.state[j]),
                ));
            }
            state.extend_from_slice(&o.state);
        }
        self.normalizers.obs.normalize(&mut state);
        let state = Tensor::from_slice(&state)
            .view([1, no as i64, d.state_dim as i64])
            .to_device(self.device);
        let image = match d.image_size {
            Some([h, w]) => {
                let mut px = Vec::with_capacity(no * 3 * (h * w) as usize);
                for (i, o) in window.iter().enumerate() {
                    let f = o.image.as_ref().ok_or_else(|| {
                        VadfError::invalid(
                            "observation",
                            format!("observation {i} has no image; the policy uses images"),
                        )
                    })?;
                    if f.height != h || f.width != w {
                        return Err(VadfError::shape(
                            format!("observation {i} image"),
                            format!("{h}x{w}"),
                            format!("{}x{}", f.height, f.width),
                        ));
                    }
                    for c in 0..3 {
                        px.extend(f.data.iter().skip(c).step_by(3).map(|&v| v as f32 / 255.0));
                    }
                }
                Some(
                    Tensor::from_slice(&px)
                        .view([1, no as i64, 3, h as i64, w as i64])
                        .to_device(self.device),
                )
            }
            None => None,
        };
        let points = match d.n_points {
            Some(n) => {
                let mut v: Vec<f32> = Vec::with_capacity(no * n * 3);
                for (i, o) in window.iter().enumerate() {
                    let c = o.points.as_ref().ok_or_else(|| {
                        VadfError::invalid(
                            "observation",
                            format!("observation {i} has no point cloud; the policy uses points"),
                        )
                    })?;
                    if c.points.len() != n {
                        return Err(VadfError::shape(
                            format!("observation {i} point cloud"),
                            format!("{n} points"),
                            format!("{} points", c.points.len()),
                        ));
                    }
                    v.extend(c.points.iter().flatten());
                }
                Some(
                    Tensor::from_slice(&v)
                        .view([1, no as i64, n as i64, 3])
                        .to_device(self.device),
                )
            }
            None => None,
        };
        Ok(ObsBatch {
            state,
            image,
            points,
        })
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
            return Err(VadfError::invalid(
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
            return Err(VadfError::invalid(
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
