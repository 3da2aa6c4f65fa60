//! Batch assembly and the per-sample diffusion loss, shared by training
//! steps and validation.
use tch::{Device, Kind, Tensor};
use vadf_api::rng::Rng;
use vadf_api::{Denoiser, EpisodeBuffer, NoiseScheduler, PolicyDims, PredictionType};

use crate::checkpoint::Normalizers;
use crate::data::{window_steps, Window};
use crate::error::{Result, RuntimeError};
use crate::observation::{ObsBatchBuilder, ObsStep};
use crate::rng::randn;

use super::parts::TrainParts;

/// Normalised `[B, n_obs, ...]` observations and `[B, H, A]` actions of
/// windows of a buffer.
pub(crate) fn batch_tensors(
    data: &EpisodeBuffer,
    wins: &[Window],
    dims: &PolicyDims,
    norms: &Normalizers,
    device: Device,
) -> Result<(vadf_api::ObsBatch, Tensor)> {
    let (h, no, ad) = (dims.horizon, dims.n_obs_steps, dims.action_dim);
    if dims.image_size.is_some() && data.frames.is_none() {
        return Err(RuntimeError::invalid(
            "dataset",
            "the policy uses images (policy.image_size is set) but the dataset has no frames",
        ));
    }
    if dims.n_points.is_some() && data.points.is_none() {
        return Err(RuntimeError::invalid(
            "dataset",
            "the policy uses point clouds (policy.n_points is set) but the dataset has none",
        ));
    }
    let mut obs = ObsBatchBuilder::new(dims, wins.len());
    let mut action = Vec::with_capacity(wins.len() * h * ad);
    for &w in wins {
        let steps = window_steps(data, w, h);
        for &t in &steps[..no] {
            let step = ObsStep {
                state: data.state_row(t),
                image: data.frames.as_ref().map(|f| &f[t]),
                points: data.points.as_ref().map(|p| &p[t]),
            };
            obs.push(&|| format!("step {t} of the dataset"), step)?;
        }
        for &t in &steps {
            action.extend_from_slice(data.action_row(t));
        }
    }
    norms.action.normalize(&mut action);
    let action = Tensor::from_slice(&action)
        .view([wins.len() as i64, h as i64, ad as i64])
        .to_device(device);
    Ok((obs.finish(&norms.obs, device)?, action))
}

/// The denoiser and noise scheduler of a run, for computing losses.
pub(crate) struct LossModel<'a> {
    pub denoiser: &'a dyn Denoiser,
    pub noise: &'a dyn NoiseScheduler,
    pub dims: &'a PolicyDims,
    pub device: Device,
}

impl<'a> LossModel<'a> {
    /// The loss model of a run's parts.
    pub(crate) fn of(parts: &'a TrainParts) -> Self {
        LossModel {
            denoiser: parts.denoiser.as_ref(),
            noise: parts.noise.as_ref(),
            dims: &parts.dims,
            device: parts.device,
        }
    }

    /// Gaussian noise `[n, H, A]` for `n` samples, drawn from `rng`.
    pub(crate) fn noise(&self, n: usize, rng: &mut Rng) -> Tensor {
        let d = self.dims;
        randn(
            rng,
            &[n as i64, d.horizon as i64, d.action_dim as i64],
            self.device,
        )
    }

    /// Per-sample MSE `[B]` (mean over horizon × action_dim) at timesteps
    /// `ts` with `noise` (`[B, H, A]`, [`LossModel::noise`]), target ε or x₀
    /// per the scheduler.
    pub(crate) fn per_sample_loss(
        &self,
        obs: &vadf_api::ObsBatch,
        action: Tensor,
        ts: &[i64],
        noise: Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let t = Tensor::from_slice(ts).to_device(self.device);
        let noisy = self.noise.add_noise(&action, &noise, &t)?;
        let cond = self.denoiser.encode(obs, train)?;
        let pred = self.denoiser.predict(&noisy, &t, &cond, train)?;
        if pred.size() != noisy.size() {
            return Err(RuntimeError::shape(
                "denoiser output",
                format!("{:?} (like the noisy sample)", noisy.size()),
                format!("{:?}", pred.size()),
            ));
        }
        let target = match self.noise.prediction_type() {
            PredictionType::Epsilon => noise,
            PredictionType::Sample => action,
        };
        Ok((pred - target)
            .square()
            .mean_dim(&[1i64, 2][..], false, Kind::Float))
    }
}
