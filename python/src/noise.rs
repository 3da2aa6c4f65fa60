//! `vadf.noise`'s native side: the DDPM / DDIM noise schedulers on torch tensors.
use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::convert::{tensor_of, to_py, Spec, TensorArg};
use crate::error::{call, Raise};

/// A noise scheduler (`ddpm`, `ddim`): forward noising and reverse steps.
#[pyclass(module = "vadf._native")]
pub struct NoiseScheduler {
    kind: String,
    inner: Box<dyn vadf_api::NoiseScheduler>,
}

#[pymethods]
impl NoiseScheduler {
    #[new]
    #[pyo3(signature = (table=None, config=None, key="noise", overrides=vec![], root=None))]
    fn new(
        table: Option<&Bound<'_, PyDict>>,
        config: Option<PathBuf>,
        key: &str,
        overrides: Vec<String>,
        root: Option<PathBuf>,
    ) -> PyResult<Self> {
        let spec = Spec::new(table, config, overrides, key, None, None, root)?;
        let (kind, inner) = spec
            .build(|ctx, t| Ok((ctx.kind_of(t)?, ctx.registry.build_noise_scheduler(ctx, t)?)))?;
        Ok(NoiseScheduler { kind, inner })
    }

    /// The plugin's name.
    #[getter]
    fn kind(&self) -> &str {
        &self.kind
    }

    /// Training timesteps K.
    #[getter]
    fn num_train_timesteps(&self) -> usize {
        self.inner.num_train_timesteps()
    }

    /// `"epsilon"`, `"sample"` (or what the scheduler was configured with).
    #[getter]
    fn prediction_type(&self) -> String {
        format!("{:?}", self.inner.prediction_type()).to_lowercase()
    }

    /// Whether `step` adds fresh noise (DDPM) or is deterministic (DDIM, η = 0).
    #[getter]
    fn needs_variance_noise(&self) -> bool {
        self.inner.needs_variance_noise()
    }

    /// ᾱ per training timestep (float64 tensor).
    #[getter]
    fn alphas_cumprod(&self, py: Python<'_>) -> PyResult<PyObject> {
        to_py(py, tensor_of(self.inner.alphas_cumprod()))
    }

    /// β per training timestep (float64 tensor).
    #[getter]
    fn betas(&self, py: Python<'_>) -> PyResult<PyObject> {
        to_py(py, tensor_of(self.inner.betas()))
    }

    /// The descending timesteps of an `n_denoise_steps` reverse process.
    fn timesteps(&self, py: Python<'_>, n_denoise_steps: usize) -> PyResult<Vec<i64>> {
        call(py, "timesteps", || -> Result<_, Raise> {
            Ok(self.inner.timesteps(n_denoise_steps)?)
        })
    }

    /// `sqrt(ᾱ_t) x₀ + sqrt(1-ᾱ_t) ε` for per-sample `timesteps` `[B]`.
    fn add_noise(
        &self,
        py: Python<'_>,
        original: TensorArg,
        noise: TensorArg,
        timesteps: TensorArg,
    ) -> PyResult<PyObject> {
        let out = call(py, "add_noise", move || -> Result<_, Raise> {
            Ok(self.inner.add_noise(&original, &noise, &timesteps)?)
        })?;
        to_py(py, out)
    }

    /// One reverse step from `timestep` of an `n_denoise_steps` process.
    #[pyo3(signature = (model_output, timestep, sample, n_denoise_steps, variance_noise=None))]
    fn step(
        &self,
        py: Python<'_>,
        model_output: TensorArg,
        timestep: i64,
        sample: TensorArg,
        n_denoise_steps: usize,
        variance_noise: Option<TensorArg>,
    ) -> PyResult<PyObject> {
        let out = call(py, "step", move || -> Result<_, Raise> {
            Ok(self.inner.step(
                &model_output,
                timestep,
                &sample,
                n_denoise_steps,
                variance_noise.as_deref(),
            )?)
        })?;
        to_py(py, out)
    }
}
