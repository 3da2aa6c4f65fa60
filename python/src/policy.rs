//! `vadf.Policy`'s native side: a trained checkpoint (vadf's, or one
//! imported from Diffusion Policy / LeRobot) predicting action chunks.
use std::path::PathBuf;
use std::sync::Mutex;

use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use vadf_api::rng::{seeded, Rng};
use vadf_api::{Budget, Observation};
use vadf_runtime::checkpoint::Weights;
use vadf_runtime::AllowList;

use crate::convert::{lock, observation, to_py, TensorArg};
use crate::error::{call, invalid, Raise};

/// A diffusion policy loaded from a checkpoint directory.
#[pyclass(module = "vadf._native")]
pub struct Policy {
    inner: Mutex<(vadf_runtime::policy::Policy, Rng)>,
    dims: vadf_api::PolicyDims,
}

/// One observation of a history: a dict with `state` and optionally `image`.
fn history_entry(o: &Bound<'_, PyAny>, i: usize) -> PyResult<Observation> {
    let d = o.downcast::<PyDict>().map_err(|_| {
        invalid(
            "observation history",
            format!("entry {i} is not a dict with `state` (and `image`)"),
        )
    })?;
    let state: TensorArg = d
        .get_item("state")?
        .ok_or_else(|| invalid("observation history", format!("entry {i} has no `state`")))?
        .extract()?;
    let image: Option<TensorArg> = match d.get_item("image")? {
        Some(v) if !v.is_none() => Some(v.extract()?),
        _ => None,
    };
    observation(&state, image.as_deref()).map_err(|e| e.0)
}

#[pymethods]
impl Policy {
    /// Loads `checkpoint` (a directory `vadf train` or `vadf import` wrote):
    /// its config rebuilds the backbone and the noise scheduler; `weights`
    /// is `"ema"` (default, what Diffusion Policy evaluates) or `"model"`.
    /// Dynamic plugin libraries it names load only when listed in `allow_plugins`.
    #[new]
    #[pyo3(signature = (checkpoint, weights="ema", seed=0, allow_plugins=vec![]))]
    fn new(
        py: Python<'_>,
        checkpoint: PathBuf,
        weights: &str,
        seed: u64,
        allow_plugins: Vec<PathBuf>,
    ) -> PyResult<Self> {
        let w = match weights {
            "ema" => Weights::Ema,
            "model" => Weights::Model,
            other => {
                return Err(invalid(
                    "weights",
                    format!("`{other}`; valid: \"ema\", \"model\""),
                ))
            }
        };
        let policy = call(py, "Policy.load", || -> Result<_, Raise> {
            let mut allow = AllowList::none();
            for p in &allow_plugins {
                allow.allow(p)?;
            }
            Ok(vadf_runtime::policy::Policy::load(
                &checkpoint,
                w,
                seed,
                &allow,
            )?)
        })?;
        let dims = policy.dims().clone();
        Ok(Policy {
            inner: Mutex::new((policy, seeded(seed))),
            dims,
        })
    }

    /// The policy's dims (`state_dim`, `action_dim`, `horizon`, `n_obs_steps`, `n_action_steps`, ...).
    #[getter]
    fn dims<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        pythonize::pythonize(py, &self.dims).map_err(|e| invalid("dims", e))
    }

    /// One action chunk from the recent observations (oldest first, each a
    /// dict with `state` and, for image policies, `image` uint8 `[H, W, 3]`),
    /// denoised in `n_denoise_steps`: `{"action": the n_action_steps rows the
    /// robot executes, "action_pred": the whole horizon}` (Diffusion Policy's
    /// `predict_action` keys), robot units, float32. `seed` draws the noise
    /// from a fresh generator; without it the policy's own advances.
    #[pyo3(signature = (obs_history, n_denoise_steps, n_action_steps=None, seed=None))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        obs_history: &Bound<'py, PyList>,
        n_denoise_steps: usize,
        n_action_steps: Option<usize>,
        seed: Option<u64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let history = obs_history
            .iter()
            .enumerate()
            .map(|(i, o)| history_entry(&o, i))
            .collect::<PyResult<Vec<_>>>()?;
        let budget = Budget {
            n_action_steps: n_action_steps.unwrap_or(self.dims.n_action_steps),
            n_denoise_steps,
        };
        let start = self.dims.n_obs_steps as i64 - 1;
        let (executed, full) = call(py, "predict", || -> Result<_, Raise> {
            let mut g = lock(&self.inner)?;
            let (policy, own) = &mut *g;
            let mut fresh = seed.map(seeded);
            let rng = fresh.as_mut().unwrap_or(own);
            let chunk = policy.predict_chunk(&history, budget, rng)?;
            let flat: Vec<f32> = chunk.actions.iter().flatten().copied().collect();
            let full = tch::Tensor::from_slice(&flat).view([chunk.actions.len() as i64, -1]);
            let executed = full.narrow(0, start, budget.n_action_steps as i64);
            Ok((executed, full))
        })?;
        let d = PyDict::new(py);
        d.set_item("action", to_py(py, executed)?)?;
        d.set_item("action_pred", to_py(py, full)?)?;
        Ok(d)
    }
}
