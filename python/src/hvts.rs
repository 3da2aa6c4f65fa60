//! `vadf.hvts`'s native side: the schedulers (`fixed`, `hvts`: non-blocking
//! stage recognition on their own threads, as in the Rust rollout) and the
//! offline planning of a schedule table.
use std::path::PathBuf;
use std::sync::Mutex;

use pyo3::prelude::*;
use pyo3::types::PyDict;
use vadf_api::DemoTrace;

use crate::convert::{lock, observation, Spec, TensorArg};
use crate::data::Dataset;
use crate::error::{call, invalid, Raise};

/// A chunk scheduler: sees every observation, gives each chunk its budget.
#[pyclass(module = "vadf._native")]
pub struct Scheduler {
    kind: String,
    inner: Mutex<Box<dyn vadf_api::Scheduler>>,
}

#[pymethods]
impl Scheduler {
    #[new]
    #[pyo3(signature = (table=None, config=None, key="scheduler", overrides=vec![], policy=None, seed=None, root=None))]
    #[allow(clippy::too_many_arguments)] // the Python signature
    fn new(
        py: Python<'_>,
        table: Option<&Bound<'_, PyDict>>,
        config: Option<PathBuf>,
        key: &str,
        overrides: Vec<String>,
        policy: Option<&Bound<'_, PyDict>>,
        seed: Option<u64>,
        root: Option<PathBuf>,
    ) -> PyResult<Self> {
        if table.is_some() && policy.is_none() {
            return Err(invalid(
                "policy",
                "a scheduler needs the policy's dims: give policy={\"state_dim\": .., \"action_dim\": .., \"horizon\": .., \"n_obs_steps\": .., \"n_action_steps\": ..}",
            ));
        }
        let spec = Spec::new(table, config, overrides, key, policy, seed, root)?;
        // Building an `hvts` scheduler builds its oracle (a VLM client, perhaps).
        let (kind, inner) = call(py, "Scheduler", || -> Result<_, Raise> {
            Ok(spec.build(|ctx, t| Ok((ctx.kind_of(t)?, ctx.registry.build_scheduler(ctx, t)?)))?)
        })?;
        Ok(Scheduler {
            kind,
            inner: Mutex::new(inner),
        })
    }

    /// The plugin's name.
    #[getter]
    fn kind(&self) -> &str {
        &self.kind
    }

    /// Starts an episode.
    fn reset(&self, py: Python<'_>, seed: u64) -> PyResult<()> {
        call(py, "reset", || -> Result<_, Raise> {
            Ok(lock(&self.inner)?.reset(seed)?)
        })
    }

    /// Sees one control step's observation (state, and the camera frame as
    /// a uint8 tensor `[H, W, 3]` when there is one).
    #[pyo3(signature = (step, state, image=None))]
    fn observe(
        &self,
        py: Python<'_>,
        step: usize,
        state: TensorArg,
        image: Option<TensorArg>,
    ) -> PyResult<()> {
        let obs = observation(&state, image.as_deref()).map_err(|e| e.0)?;
        call(py, "observe", || -> Result<_, Raise> {
            Ok(lock(&self.inner)?.observe(step, &obs)?)
        })
    }

    /// The budget of the chunk starting at `step`:
    /// `(n_action_steps, n_denoise_steps, stage, note)`.
    fn plan(
        &self,
        py: Python<'_>,
        step: usize,
    ) -> PyResult<(usize, usize, Option<String>, Option<String>)> {
        let p = call(py, "plan", || -> Result<_, Raise> {
            Ok(lock(&self.inner)?.plan(step)?)
        })?;
        Ok((
            p.budget.n_action_steps,
            p.budget.n_denoise_steps,
            p.stage,
            p.note,
        ))
    }
}

/// Plans (or, unless `force`, reuses) the schedule table of an `hvts`
/// scheduler table with the first `n_demos` demonstrations of `dataset` (or
/// of the config's `[dataset]`); returns the table as a dict.
#[pyfunction]
#[pyo3(signature = (table=None, config=None, key="scheduler", overrides=vec![], policy=None, seed=None, root=None, dataset=None, n_demos=10, force=false))]
#[allow(clippy::too_many_arguments)]
pub fn plan_table<'py>(
    py: Python<'py>,
    table: Option<&Bound<'py, PyDict>>,
    config: Option<PathBuf>,
    key: &str,
    overrides: Vec<String>,
    policy: Option<&Bound<'py, PyDict>>,
    seed: Option<u64>,
    root: Option<PathBuf>,
    dataset: Option<PyRef<'py, Dataset>>,
    n_demos: usize,
    force: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let spec = Spec::new(table, config, overrides, key, policy, seed, root)?;
    let demos: Vec<DemoTrace> = match (&dataset, spec.composition()) {
        (Some(d), _) => d.demos(py, n_demos)?,
        (None, Some(comp)) => Dataset::from_composition(comp)?.demos(py, n_demos)?,
        (None, None) => {
            return Err(invalid(
                "dataset",
                "planning needs demonstrations: give dataset=vadf.data.Dataset(...)",
            ))
        }
    };
    let t = call(py, "plan_table", || -> Result<_, Raise> {
        Ok(spec.build(|ctx, t| vadf_hvts::plan_for_config(ctx, t, demos, force))?)
    })?;
    pythonize::pythonize(py, &t).map_err(|e| invalid("schedule table", e))
}
