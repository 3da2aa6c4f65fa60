//! `vadf.aln`'s native side: every registered timestep sampler and episode
//! sampler (ALN's learned π, the trajectory re-weighting, and the baselines)
//! on torch tensors, with their checkpoint state as a `state_dict`.
use std::path::PathBuf;
use std::sync::Mutex;

use pyo3::prelude::*;
use pyo3::types::PyDict;
use vadf_api::rng::{seeded, Rng};
use vadf_api::{ComponentState, TrainProgress};

use crate::convert::{lock, tensor_of, to_py, values, Spec, TensorArg};
use crate::error::{call, invalid, Raise};

/// The `state_dict` of a component: its JSON state as text and its tensors.
fn state_dict<'py>(py: Python<'py>, kind: &str, s: ComponentState) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("kind", kind)?;
    d.set_item("json", s.json.to_string())?;
    let t = PyDict::new(py);
    for (name, tensor) in s.tensors {
        t.set_item(name, to_py(py, tensor)?)?;
    }
    d.set_item("tensors", t)?;
    Ok(d)
}

/// Reads a `state_dict` back (checking it belongs to a component of `kind`).
fn component_state(kind: &str, d: &Bound<'_, PyDict>) -> PyResult<ComponentState> {
    let get = |k: &str| {
        d.get_item(k)?.ok_or_else(|| {
            invalid(
                "state_dict",
                format!("no `{k}` entry; give what state_dict() returned"),
            )
        })
    };
    let found: String = get("kind")?.extract()?;
    if found != kind {
        return Err(invalid(
            "state_dict",
            format!("it is the state of a `{found}` sampler; this one is `{kind}`"),
        ));
    }
    let text: String = get("json")?.extract()?;
    let json = serde_json::from_str(&text)
        .map_err(|e| invalid("state_dict", format!("`json` is not JSON: {e}")))?;
    let mut tensors = Vec::new();
    for (k, v) in get("tensors")?.downcast::<PyDict>()?.iter() {
        let t: TensorArg = v.extract()?;
        tensors.push((k.extract::<String>()?, t.0));
    }
    Ok(ComponentState { json, tensors })
}

fn progress(step: usize, total_steps: usize) -> PyResult<TrainProgress> {
    if total_steps == 0 || step > total_steps {
        return Err(invalid(
            "progress",
            format!("step {step} of total_steps {total_steps}: need 0 <= step <= total_steps, total_steps >= 1"),
        ));
    }
    Ok(TrainProgress { step, total_steps })
}

/// A sampler and its own generator, shared by the two pyclasses below.
struct Held<S: ?Sized> {
    kind: String,
    inner: Mutex<(Box<S>, Rng)>,
}

impl<S: ?Sized + Send> Held<S> {
    fn new(kind: String, sampler: Box<S>, seed: u64) -> Self {
        Held {
            kind,
            inner: Mutex::new((sampler, seeded(seed))),
        }
    }

    /// Runs `f` on the sampler with the GIL released; its generator is a
    /// fresh one from `seed`, or the sampler's own.
    fn with<T: Send>(
        &self,
        py: Python<'_>,
        what: &str,
        seed: Option<u64>,
        f: impl FnOnce(&mut S, &mut Rng) -> vadf_api::Result<T> + Send,
    ) -> PyResult<T> {
        call(py, what, move || -> Result<T, Raise> {
            let mut g = lock(&self.inner)?;
            let (sampler, own) = &mut *g;
            let mut fresh = seed.map(seeded);
            Ok(f(sampler, fresh.as_mut().unwrap_or(own))?)
        })
    }

    /// The `state_dict` of `save`'s state.
    fn state_dict<'py>(
        &self,
        py: Python<'py>,
        save: impl FnOnce(&S) -> vadf_api::Result<ComponentState> + Send,
    ) -> PyResult<Bound<'py, PyDict>> {
        let s = self.with(py, "state_dict", None, |s, _| save(s))?;
        state_dict(py, &self.kind, s)
    }

    /// Restores a `state_dict` with `load`.
    fn load_state_dict(
        &self,
        py: Python<'_>,
        state: &Bound<'_, PyDict>,
        load: impl FnOnce(&mut S, &ComponentState) -> vadf_api::Result<()> + Send,
    ) -> PyResult<()> {
        let c = component_state(&self.kind, state)?;
        self.with(py, "load_state_dict", None, move |s, _| load(s, &c))
    }
}

/// A timestep sampler (`uniform`, `importance`, `aln`, `min-snr`, `kim`, ...).
#[pyclass(module = "vadf._native")]
pub struct TimestepSampler(Held<dyn vadf_api::TimestepSampler>);

#[pymethods]
impl TimestepSampler {
    #[new]
    #[pyo3(signature = (table=None, config=None, key="train.timestep_sampler", overrides=vec![], seed=None, root=None))]
    fn new(
        table: Option<&Bound<'_, PyDict>>,
        config: Option<PathBuf>,
        key: &str,
        overrides: Vec<String>,
        seed: Option<u64>,
        root: Option<PathBuf>,
    ) -> PyResult<Self> {
        let spec = Spec::new(table, config, overrides, key, None, seed, root)?;
        let (kind, sampler) = spec.build(|ctx, t| {
            Ok((
                ctx.kind_of(t)?,
                ctx.registry.build_timestep_sampler(ctx, t)?,
            ))
        })?;
        Ok(TimestepSampler(Held::new(kind, sampler, spec.seed())))
    }

    /// The plugin's name.
    #[getter]
    fn kind(&self) -> &str {
        &self.0.kind
    }

    /// `batch_size` timesteps (int64 tensor), from the sampler's own
    /// generator or, with `seed`, from a fresh one seeded with it.
    #[pyo3(signature = (batch_size, seed=None))]
    fn sample(&self, py: Python<'_>, batch_size: usize, seed: Option<u64>) -> PyResult<PyObject> {
        let ts = self
            .0
            .with(py, "sample", seed, |s, rng| s.sample(batch_size, rng))?;
        to_py(py, tensor_of(&ts))
    }

    /// Per-sample loss weights (float32) for the drawn `timesteps` (1 unless
    /// the sampler debiases or re-weights, as `importance` and `min-snr` do).
    fn loss_weights(&self, py: Python<'_>, timesteps: TensorArg) -> PyResult<PyObject> {
        let ts = values::<i64>(&timesteps, "timesteps").map_err(|e| e.0)?;
        let w = self
            .0
            .with(py, "loss_weights", None, |s, _| Ok(s.loss_weights(&ts)))?;
        to_py(py, tensor_of(&w))
    }

    /// Feeds back the per-sample losses of the batch drawn at `timesteps`.
    #[pyo3(signature = (timesteps, losses, step, total_steps))]
    fn update(
        &self,
        py: Python<'_>,
        timesteps: TensorArg,
        losses: TensorArg,
        step: usize,
        total_steps: usize,
    ) -> PyResult<()> {
        let ts = values::<i64>(&timesteps, "timesteps").map_err(|e| e.0)?;
        let ls = values::<f32>(&losses.detach(), "losses").map_err(|e| e.0)?;
        let p = progress(step, total_steps)?;
        self.0
            .with(py, "update", None, |s, _| s.update(&ts, &ls, p))
    }

    /// π(k) over the training timesteps (float32).
    fn probs(&self, py: Python<'_>) -> PyResult<PyObject> {
        let p = self
            .0
            .with(py, "probs", None, |s, _| Ok(s.distribution()))?;
        to_py(py, tensor_of(&p))
    }

    /// The sampler's checkpoint state.
    fn state_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.0.state_dict(py, |s| s.save_state())
    }

    /// Restores [`TimestepSampler::state_dict`]'s output.
    fn load_state_dict(&self, py: Python<'_>, state: &Bound<'_, PyDict>) -> PyResult<()> {
        self.0.load_state_dict(py, state, |s, c| s.load_state(c))
    }
}

/// An episode sampler (`uniform`, `aln-reweight`): which trajectories form a batch.
#[pyclass(module = "vadf._native")]
pub struct EpisodeSampler(Held<dyn vadf_api::EpisodeSampler>);

#[pymethods]
impl EpisodeSampler {
    #[new]
    #[pyo3(signature = (table=None, config=None, key="train.episode_sampler", overrides=vec![], seed=None, root=None))]
    fn new(
        table: Option<&Bound<'_, PyDict>>,
        config: Option<PathBuf>,
        key: &str,
        overrides: Vec<String>,
        seed: Option<u64>,
        root: Option<PathBuf>,
    ) -> PyResult<Self> {
        let spec = Spec::new(table, config, overrides, key, None, seed, root)?;
        let (kind, sampler) = spec
            .build(|ctx, t| Ok((ctx.kind_of(t)?, ctx.registry.build_episode_sampler(ctx, t)?)))?;
        Ok(EpisodeSampler(Held::new(kind, sampler, spec.seed())))
    }

    /// The plugin's name.
    #[getter]
    fn kind(&self) -> &str {
        &self.0.kind
    }

    /// Declares the episodes: the number of training windows of each.
    fn init(&self, py: Python<'_>, windows_per_episode: Vec<usize>) -> PyResult<()> {
        self.0
            .with(py, "init", None, |s, _| s.init(&windows_per_episode))
    }

    /// `batch_size` episode indices (int64 tensor).
    #[pyo3(signature = (batch_size, seed=None))]
    fn sample(&self, py: Python<'_>, batch_size: usize, seed: Option<u64>) -> PyResult<PyObject> {
        let eps = self
            .0
            .with(py, "sample", seed, |s, rng| s.sample(batch_size, rng))?;
        let eps: Vec<i64> = eps.into_iter().map(|e| e as i64).collect();
        to_py(py, tensor_of(&eps))
    }

    /// Feeds back a batch: per sample its episode, timestep and loss.
    #[pyo3(signature = (episodes, timesteps, losses, step, total_steps))]
    fn update(
        &self,
        py: Python<'_>,
        episodes: TensorArg,
        timesteps: TensorArg,
        losses: TensorArg,
        step: usize,
        total_steps: usize,
    ) -> PyResult<()> {
        let eps = values::<i64>(&episodes, "episodes").map_err(|e| e.0)?;
        if let Some(bad) = eps.iter().find(|&&e| e < 0) {
            return Err(invalid(
                "episodes",
                format!("episode index {bad} is negative"),
            ));
        }
        let eps: Vec<usize> = eps.into_iter().map(|e| e as usize).collect();
        let ts = values::<i64>(&timesteps, "timesteps").map_err(|e| e.0)?;
        let ls = values::<f32>(&losses.detach(), "losses").map_err(|e| e.0)?;
        let p = progress(step, total_steps)?;
        self.0
            .with(py, "update", None, |s, _| s.update(&eps, &ts, &ls, p))
    }

    /// The current weight of each episode (float32).
    fn weights(&self, py: Python<'_>) -> PyResult<PyObject> {
        let w = self.0.with(py, "weights", None, |s, _| Ok(s.weights()))?;
        to_py(py, tensor_of(&w))
    }

    /// The sampler's checkpoint state.
    fn state_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.0.state_dict(py, |s| s.save_state())
    }

    /// Restores [`EpisodeSampler::state_dict`]'s output.
    fn load_state_dict(&self, py: Python<'_>, state: &Bound<'_, PyDict>) -> PyResult<()> {
        self.0.load_state_dict(py, state, |s, c| s.load_state(c))
    }
}
