//! DDPM, as diffusers' `DDPMScheduler` for the options Diffusion Policy uses.
use serde::{Deserialize, Serialize};
use tch::Tensor;
use vadf_api::{NoiseScheduler, PredictionType};

use crate::schedule::{check_step_inputs, next_in_list, offset_needs_leading, pow_half};
use crate::{BetaSchedule, NoiseError, Schedule, TimestepSpacing};

/// The variance of the added noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum VarianceType {
    /// The posterior variance β̃_t (clamped at 1e-20); Diffusion Policy's choice.
    #[default]
    FixedSmall,
    /// β_t of the step.
    FixedLarge,
}

/// Configuration of [`Ddpm`]; also the `ddpm` plugin's TOML table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpmConfig {
    /// Training timesteps K.
    pub num_train_timesteps: usize,
    /// First β of the linear schedule.
    pub beta_start: f64,
    /// Last β of the linear schedule.
    pub beta_end: f64,
    /// How β is spread.
    pub beta_schedule: BetaSchedule,
    /// Variance of the noise added per step.
    pub variance_type: VarianceType,
    /// Clamp the predicted x₀ to `[-clip_sample_range, clip_sample_range]`.
    pub clip_sample: bool,
    /// Bound of the x₀ clamp.
    pub clip_sample_range: f64,
    /// What the model predicts.
    pub prediction_type: PredictionType,
    /// Added to every inference timestep (leading spacing only).
    pub steps_offset: usize,
    /// How the inference timesteps are spread.
    pub timestep_spacing: TimestepSpacing,
}

impl Default for DdpmConfig {
    fn default() -> Self {
        DdpmConfig {
            num_train_timesteps: 100,
            beta_start: 1e-4,
            beta_end: 0.02,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            variance_type: VarianceType::FixedSmall,
            clip_sample: true,
            clip_sample_range: 1.0,
            prediction_type: PredictionType::Epsilon,
            steps_offset: 0,
            timestep_spacing: TimestepSpacing::Leading,
        }
    }
}

/// Checks shared by both configs.
pub(crate) fn check_common(
    k: usize,
    clip_sample_range: f64,
    steps_offset: usize,
    timestep_spacing: TimestepSpacing,
) -> Result<(), NoiseError> {
    if !(1..=100_000).contains(&k) {
        return Err(NoiseError::Config {
            key: "num_train_timesteps",
            message: format!("{k} is out of range; valid: 1 ..= 100000"),
        });
    }
    if !(clip_sample_range.is_finite() && clip_sample_range > 0.0) {
        return Err(NoiseError::Config {
            key: "clip_sample_range",
            message: format!("{clip_sample_range} must be a positive finite number"),
        });
    }
    if steps_offset >= k {
        return Err(NoiseError::Config {
            key: "steps_offset",
            message: format!("{steps_offset} must be below num_train_timesteps = {k}"),
        });
    }
    if steps_offset != 0 && timestep_spacing != TimestepSpacing::Leading {
        return Err(offset_needs_leading(timestep_spacing, steps_offset));
    }
    Ok(())
}

impl DdpmConfig {
    /// Checks every value without building anything.
    pub fn validate(&self) -> Result<(), NoiseError> {
        check_common(
            self.num_train_timesteps,
            self.clip_sample_range,
            self.steps_offset,
            self.timestep_spacing,
        )?;
        Schedule::new(
            self.num_train_timesteps,
            self.beta_schedule,
            self.beta_start,
            self.beta_end,
        )
        .map(|_| ())
    }
}

/// DDPM reverse process (ancestral sampling); pure in the step count.
#[derive(Debug, Clone)]
pub struct Ddpm {
    config: DdpmConfig,
    schedule: Schedule,
}

impl Ddpm {
    /// Builds the scheduler, checking the config.
    pub fn new(config: DdpmConfig) -> Result<Self, NoiseError> {
        config.validate()?;
        let schedule = Schedule::new(
            config.num_train_timesteps,
            config.beta_schedule,
            config.beta_start,
            config.beta_end,
        )?;
        Ok(Ddpm { config, schedule })
    }

    /// The configuration.
    pub fn config(&self) -> &DdpmConfig {
        &self.config
    }

    /// The β / ᾱ tables.
    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// The `n_d` descending inference timesteps (the configured spacing).
    pub fn timesteps(&self, n_denoise_steps: usize) -> Result<Vec<i64>, NoiseError> {
        self.config.timestep_spacing.timesteps(
            self.config.num_train_timesteps,
            n_denoise_steps,
            self.config.steps_offset,
        )
    }

    /// The timestep after `t` in an `n_d`-step process (`-1` after the last),
    /// as diffusers' `previous_timestep`: the next value of `timesteps(n_d)`;
    /// `t` must be one of them.
    pub fn previous_timestep(&self, t: i64, n_denoise_steps: usize) -> Result<i64, NoiseError> {
        let ts = self.timesteps(n_denoise_steps)?;
        self.schedule.check_timestep(t)?;
        next_in_list(&ts, t, "DDPM", self.config.timestep_spacing)
    }

    /// One reverse step; also returns the (clipped) predicted x₀.
    pub fn step_with_x0(
        &self,
        model_output: &Tensor,
        timestep: i64,
        sample: &Tensor,
        n_denoise_steps: usize,
        variance_noise: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor), NoiseError> {
        let t = timestep;
        let prev_t = self.previous_timestep(t, n_denoise_steps)?;
        check_step_inputs(model_output, t, sample, variance_noise)?;
        let noise = if t > 0 {
            Some(variance_noise.ok_or(NoiseError::MissingVarianceNoise { timestep: t })?)
        } else {
            None
        };

        // 1. alphas, betas (float32 scalars, as diffusers' 0-d tensors)
        let alpha_prod_t = self.schedule.ac(t);
        let alpha_prod_t_prev = if prev_t >= 0 {
            self.schedule.ac(prev_t)
        } else {
            1.0f32
        };
        let beta_prod_t = 1.0f32 - alpha_prod_t;
        let beta_prod_t_prev = 1.0f32 - alpha_prod_t_prev;
        let current_alpha_t = alpha_prod_t / alpha_prod_t_prev;
        let current_beta_t = 1.0f32 - current_alpha_t;

        // 2. predicted x₀
        let mut x0 = match self.config.prediction_type {
            PredictionType::Epsilon => sample
                .f_sub(&model_output.f_mul_scalar(pow_half(beta_prod_t)? as f64)?)?
                .f_div_scalar(pow_half(alpha_prod_t)? as f64)?,
            PredictionType::Sample => model_output.shallow_clone(),
        };
        // 3. clip
        if self.config.clip_sample {
            let r = self.config.clip_sample_range;
            x0 = x0.f_clamp(-r, r)?;
        }
        // 4. coefficients of formula (7)
        let x0_coeff = (pow_half(alpha_prod_t_prev)? * current_beta_t) / beta_prod_t;
        let cur_coeff = pow_half(current_alpha_t)? * beta_prod_t_prev / beta_prod_t;
        // 5. posterior mean
        let mut prev = x0
            .f_mul_scalar(x0_coeff as f64)?
            .f_add(&sample.f_mul_scalar(cur_coeff as f64)?)?;
        // 6. noise
        if let Some(noise) = noise {
            let variance = (1.0f32 - alpha_prod_t_prev) / (1.0f32 - alpha_prod_t) * current_beta_t;
            let variance = variance.max(1e-20);
            let variance = match self.config.variance_type {
                VarianceType::FixedSmall => variance,
                VarianceType::FixedLarge => current_beta_t,
            };
            prev = prev.f_add(&noise.f_mul_scalar(pow_half(variance)? as f64)?)?;
        }
        Ok((prev, x0))
    }
}

impl NoiseScheduler for Ddpm {
    fn num_train_timesteps(&self) -> usize {
        self.config.num_train_timesteps
    }

    fn prediction_type(&self) -> PredictionType {
        self.config.prediction_type
    }

    fn betas(&self) -> &[f64] {
        self.schedule.betas_f64()
    }

    fn alphas_cumprod(&self) -> &[f64] {
        self.schedule.alphas_cumprod_f64()
    }

    fn add_noise(
        &self,
        original: &Tensor,
        noise: &Tensor,
        timesteps: &Tensor,
    ) -> vadf_api::Result<Tensor> {
        Ok(self.schedule.add_noise(original, noise, timesteps)?)
    }

    fn timesteps(&self, n_denoise_steps: usize) -> vadf_api::Result<Vec<i64>> {
        Ok(Ddpm::timesteps(self, n_denoise_steps)?)
    }

    fn step(
        &self,
        model_output: &Tensor,
        timestep: i64,
        sample: &Tensor,
        n_denoise_steps: usize,
        variance_noise: Option<&Tensor>,
    ) -> vadf_api::Result<Tensor> {
        Ok(self
            .step_with_x0(
                model_output,
                timestep,
                sample,
                n_denoise_steps,
                variance_noise,
            )?
            .0)
    }

    fn needs_variance_noise(&self) -> bool {
        true
    }
}
