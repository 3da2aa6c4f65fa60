//! The crate's error enum.

/// Everything that can go wrong in a noise scheduler.
#[derive(Debug, thiserror::Error)]
pub enum NoiseError {
    /// A configuration value is unusable.
    #[error("invalid scheduler config `{key}`: {message}")]
    Config {
        /// The parameter name.
        key: &'static str,
        /// What was wrong and what is valid.
        message: String,
    },
    /// The step count of a reverse process is out of range.
    #[error(
        "n_denoise_steps = {n_denoise_steps} is out of range: it must be in 1 ..= {num_train_timesteps} \
         (num_train_timesteps)"
    )]
    StepCount {
        /// The step count asked for.
        n_denoise_steps: usize,
        /// K, the training timesteps.
        num_train_timesteps: usize,
    },
    /// A timestep is outside `[0, K)` or not part of the reverse process asked for.
    #[error("timestep {timestep}: {message}")]
    Timestep {
        /// The timestep given.
        timestep: i64,
        /// Why it is unusable.
        message: String,
    },
    /// A tensor has the wrong shape, kind or device.
    #[error("shape mismatch for {tensor}: expected {expected}, found {found}")]
    Shape {
        /// Which tensor.
        tensor: &'static str,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },
    /// A tensor holds NaN values.
    #[error(
        "{tensor} contains NaN values (at timestep {timestep}); the model or its input diverged"
    )]
    NaN {
        /// Which tensor.
        tensor: &'static str,
        /// The timestep of the step.
        timestep: i64,
    },
    /// `step` needs the noise of the DDPM variance term and none was given.
    #[error(
        "step at timestep {timestep} adds noise and needs `variance_noise` (a standard normal tensor \
         shaped like the sample); none was given"
    )]
    MissingVarianceNoise {
        /// The timestep of the step.
        timestep: i64,
    },
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

impl From<NoiseError> for vadf_api::VadfError {
    fn from(e: NoiseError) -> Self {
        match e {
            NoiseError::Shape {
                tensor,
                expected,
                found,
            } => vadf_api::VadfError::shape(tensor, expected, found),
            other => vadf_api::VadfError::plugin("vadf-noise", other),
        }
    }
}
