//! DDIM, as diffusers' `DDIMScheduler` for the options Diffusion Policy and DP3 use.
use serde::{Deserialize, Serialize};
use tch::Tensor;
use vadf_api::{NoiseScheduler, PredictionType};

use crate::ddpm::check_common;
use crate::schedule::{check_step_count, check_step_inputs, next_in_list, pow_f32, pow_half};
use crate::{BetaSchedule, NoiseError, Schedule, TimestepSpacing};

/// Configuration of [`Ddim`]; also the `ddim` plugin's TOML table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdimConfig {
    /// Training timesteps K.
    pub num_train_timesteps: usize,
    /// First β of the linear schedule.
    pub beta_start: f64,
    /// Last β of the linear schedule.
    pub beta_end: f64,
    /// How β is spread.
    pub beta_schedule: BetaSchedule,
    /// Clamp the predicted x₀ to `[-clip_sample_range, clip_sample_range]`.
    pub clip_sample: bool,
    /// Bound of the x₀ clamp.
    pub clip_sample_range: f64,
    /// The final step's "previous ᾱ" is 1 (true) or ᾱ₀ (false).
    pub set_alpha_to_one: bool,
    /// Added to every inference timestep (leading spacing only).
    pub steps_offset: usize,
    /// How the inference timesteps are spread.
    pub timestep_spacing: TimestepSpacing,
    /// What the model predicts.
    pub prediction_type: PredictionType,
    /// η: 0 is deterministic DDIM; 1 has DDPM's variance. Above 0, `step` needs `variance_noise`.
    pub eta: f64,
}

impl Default for DdimConfig {
    fn default() -> Self {
        DdimConfig {
            num_train_timesteps: 100,
            beta_start: 1e-4,
            beta_end: 0.02,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            clip_sample: true,
            clip_sample_range: 1.0,
            set_alpha_to_one: true,
            steps_offset: 0,
            timestep_spacing: TimestepSpacing::Leading,
            prediction_type: PredictionType::Epsilon,
            eta: 0.0,
        }
    }
}

impl DdimConfig {
    /// Checks every value without building anything.
    pub fn validate(&self) -> Result<(), NoiseError> {
        check_common(
            self.num_train_timesteps,
            self.clip_sample_range,
            self.steps_offset,
            self.timestep_spacing,
        )?;
        if !(0.0..=1.0).contains(&self.eta) {
            return Err(NoiseError::Config {
                key: "eta",
                message: format!("{} is out of range; valid: 0 ..= 1", self.eta),
            });
        }
        Schedule::new(
            self.num_train_timesteps,
            self.beta_schedule,
            self.beta_start,
            self.beta_end,
        )
        .map(|_| ())
    }
}

/// DDIM reverse process; pure in the step count.
#[derive(Debug, Clone)]
pub struct Ddim {
    config: DdimConfig,
    schedule: Schedule,
    final_alpha_cumprod: f32,
}

impl Ddim {
    /// Builds the scheduler, checking the config.
    pub fn new(config: DdimConfig) -> Result<Self, NoiseError> {
        config.validate()?;
        let schedule = Schedule::new(
            config.num_train_timesteps,
            config.beta_schedule,
            config.beta_start,
            config.beta_end,
        )?;
        let final_alpha_cumprod = if config.set_alpha_to_one {
            1.0
        } else {
            schedule.alphas_cumprod[0]
        };
        Ok(Ddim {
            config,
            schedule,
            final_alpha_cumprod,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DdimConfig {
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

    /// The timestep a step from `t` of an `n_d`-step process lands on
    /// (negative: past the end, where ᾱ is `final_alpha_cumprod`).
    ///
    /// Leading spacing: `t - K // n_d`, diffusers' formula, for any `t` in
    /// `[0, K)`. Trailing and linspace: the next value of `timesteps(n_d)`
    /// (`-1` after the last), and `t` must be one of them. diffusers 0.42.1
    /// uses `t - K // n_d` for every spacing, which lands between the
    /// process's timesteps whenever they are not `K // n_d` apart (trailing
    /// with n_d not dividing K, linspace with 1 < n_d < K) and never reaches
    /// ᾱ = 1 there; this crate follows the list instead (the two agree
    /// wherever the spacing is uniform).
    pub fn previous_timestep(&self, t: i64, n_denoise_steps: usize) -> Result<i64, NoiseError> {
        let k = self.config.num_train_timesteps;
        check_step_count(k, n_denoise_steps)?;
        self.schedule.check_timestep(t)?;
        match self.config.timestep_spacing {
            TimestepSpacing::Leading => Ok(t - (k / n_denoise_steps) as i64),
            spacing => next_in_list(&self.timesteps(n_denoise_steps)?, t, "DDIM", spacing),
        }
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
        let prev_timestep = self.previous_timestep(timestep, n_denoise_steps)?;
        check_step_inputs(model_output, timestep, sample, variance_noise)?;
        let eta = self.config.eta as f32;
        let noise = if eta > 0.0 {
            Some(variance_noise.ok_or(NoiseError::MissingVarianceNoise { timestep })?)
        } else {
            None
        };

        // 1. previous step value: `prev_timestep` above
        // 2. alphas, betas
        let alpha_prod_t = self.schedule.ac(timestep);
        let alpha_prod_t_prev = if prev_timestep >= 0 {
            self.schedule.ac(prev_timestep)
        } else {
            self.final_alpha_cumprod
        };
        let beta_prod_t = 1.0f32 - alpha_prod_t;

        // 3. predicted x₀ and ε
        let (mut x0, eps) = match self.config.prediction_type {
            PredictionType::Epsilon => (
                sample
                    .f_sub(&model_output.f_mul_scalar(pow_half(beta_prod_t)? as f64)?)?
                    .f_div_scalar(pow_half(alpha_prod_t)? as f64)?,
                model_output.shallow_clone(),
            ),
            PredictionType::Sample => (
                model_output.shallow_clone(),
                sample
                    .f_sub(&model_output.f_mul_scalar(pow_half(alpha_prod_t)? as f64)?)?
                    .f_div_scalar(pow_half(beta_prod_t)? as f64)?,
            ),
        };
        // 4. clip
        if self.config.clip_sample {
            let r = self.config.clip_sample_range;
            x0 = x0.f_clamp(-r, r)?;
        }
        // 5. σ_t(η)
        let beta_prod_t_prev = 1.0f32 - alpha_prod_t_prev;
        let variance =
            (beta_prod_t_prev / beta_prod_t) * (1.0f32 - alpha_prod_t / alpha_prod_t_prev);
        let std_dev_t = eta * pow_half(variance)?;
        // 6. direction pointing to x_t
        let dir_coeff = pow_half(1.0f32 - alpha_prod_t_prev - pow_f32(std_dev_t, 2.0)?)?;
        let direction = eps.f_mul_scalar(dir_coeff as f64)?;
        // 7. x_{t-1}
        let mut prev = x0
            .f_mul_scalar(pow_half(alpha_prod_t_prev)? as f64)?
            .f_add(&direction)?;
        if let Some(noise) = noise {
            prev = prev.f_add(&noise.f_mul_scalar(std_dev_t as f64)?)?;
        }
        Ok((prev, x0))
    }
}

impl NoiseScheduler for Ddim {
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
        Ok(Ddim::timesteps(self, n_denoise_steps)?)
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
        self.config.eta > 0.0
    }
}
