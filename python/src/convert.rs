//! What crosses the boundary: torch tensors (shared, never copied: a
//! `torch.Tensor` argument and the `tch::Tensor` the Rust side gets are the
//! same TensorImpl, and a returned tensor is wrapped, not copied), component
//! tables (a Python dict or a vadf TOML file) and observations.
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, OnceLock};

use pyo3::prelude::*;
use pyo3::types::PyDict;
use tch::{Device, Kind, Tensor};
use vadf_api::{BuildContext, Observation, PolicyDims, Registry, RgbFrame};
use vadf_runtime::Composition;

use crate::error::{api_error, invalid, runtime_error, Raise};

/// A torch tensor argument (pyo3-tch's extraction: the same tensor, no copy).
pub type TensorArg = pyo3_tch::PyTensor;

/// Wraps a Rust tensor as a `torch.Tensor` (the same storage).
pub fn to_py(py: Python<'_>, t: Tensor) -> PyResult<PyObject> {
    let ptr = t.pyobject_wrap().map_err(|e| Raise::from(e).0)?;
    // SAFETY: `pyobject_wrap` returns a new reference to a `torch.Tensor`.
    Ok(unsafe { PyObject::from_owned_ptr(py, ptr as *mut pyo3::ffi::PyObject) })
}

/// The values of a 1-D tensor (any dtype convertible to `T`'s kind).
pub fn values<T: tch::kind::Element + Copy>(t: &Tensor, what: &str) -> Result<Vec<T>, Raise> {
    if t.dim() != 1 {
        return Err(Raise(invalid(
            what,
            format!("expected a 1-D tensor, got shape {:?}", t.size()),
        )));
    }
    let c = t.to_device(Device::Cpu).to_kind(T::KIND).contiguous();
    Ok(Vec::<T>::try_from(&c)?)
}

/// A 1-D tensor of `v` (CPU).
pub fn tensor_of<T: tch::kind::Element>(v: &[T]) -> Tensor {
    Tensor::from_slice(v)
}

/// The registry of the built-in plugins (the same as the `vadf` binary's, qwen-local aside).
fn builtins() -> PyResult<&'static Registry> {
    static REGISTRY: OnceLock<Result<Registry, String>> = OnceLock::new();
    REGISTRY
        .get_or_init(|| Registry::with_builtins().map_err(|e| e.to_string()))
        .as_ref()
        .map_err(|e| crate::error::PluginRefusedError::new_err(e.clone()))
}

/// Where a component's table comes from: a Python dict, or the table at
/// `key` of a vadf TOML config (with `--set`-style overrides).
pub struct Spec {
    comp: Option<Composition>,
    table: vadf_api::toml::Table,
    key: String,
    policy: PolicyDims,
    seed: u64,
    file: PathBuf,
}

/// The dims a component built from a dict sees when no `policy` is given:
/// Diffusion Policy's defaults (only schedulers and oracles read them; their
/// Python constructors require `policy`).
fn default_dims() -> PolicyDims {
    PolicyDims {
        state_dim: 0,
        action_dim: 0,
        horizon: 16,
        n_obs_steps: 2,
        n_action_steps: 8,
        image_size: None,
        n_points: None,
        state_indices: None,
    }
}

impl Spec {
    /// From Python arguments: `table` (dict) or `config` (path) + `key`.
    pub fn new(
        table: Option<&Bound<'_, PyDict>>,
        config: Option<PathBuf>,
        overrides: Vec<String>,
        key: &str,
        policy: Option<&Bound<'_, PyDict>>,
        seed: Option<u64>,
        root: Option<PathBuf>,
    ) -> PyResult<Spec> {
        match (table, config) {
            (Some(_), Some(_)) => Err(invalid(
                "arguments",
                "give a table (keyword arguments) or a config file, not both; use `overrides` to change a config's values",
            )),
            (None, None) => Err(invalid("arguments", "give a table (keyword arguments) or a config file")),
            (None, Some(path)) => {
                let comp = Composition::load_with(&path, &overrides).map_err(runtime_error)?;
                let table = comp
                    .require(key, "this component")
                    .map_err(runtime_error)?
                    .clone();
                let dims = comp.config.policy.clone();
                let seed = seed.unwrap_or(comp.config.seed);
                Ok(Spec {
                    table,
                    key: key.into(),
                    policy: dims,
                    seed,
                    file: path,
                    comp: Some(comp),
                })
            }
            (Some(t), None) => {
                if !overrides.is_empty() {
                    return Err(invalid("overrides", "only apply to a config file; change the keyword arguments instead"));
                }
                let table: vadf_api::toml::Table = pythonize::depythonize(t).map_err(|e| {
                    invalid(key, format!("{e} (values must be str, int, float, bool, lists or dicts of them; no None)"))
                })?;
                let policy = match policy {
                    Some(p) => pythonize::depythonize(p).map_err(|e| {
                        invalid("policy", format!("{e}; give state_dim, action_dim, horizon, n_obs_steps, n_action_steps"))
                    })?,
                    None => default_dims(),
                };
                let root = match root {
                    Some(r) => r,
                    None => std::env::current_dir().map_err(|e| invalid("working directory", e))?,
                };
                Ok(Spec {
                    comp: None,
                    table,
                    key: key.into(),
                    policy,
                    seed: seed.unwrap_or(0),
                    file: root.join("<python>"),
                })
            }
        }
    }

    /// Runs `f` with the build context and the table.
    pub fn build<T>(
        &self,
        f: impl FnOnce(&BuildContext, &vadf_api::toml::Table) -> vadf_api::Result<T>,
    ) -> PyResult<T> {
        let registry = match &self.comp {
            Some(c) => &c.registry,
            None => builtins()?,
        };
        let ctx = BuildContext {
            registry,
            policy: self.policy.clone(),
            device: Device::Cpu,
            file: self.file.clone(),
            key: self.key.clone(),
            seed: self.seed,
        };
        f(&ctx, &self.table).map_err(api_error)
    }

    /// The run seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The composition, when the spec came from a config file.
    pub fn composition(&self) -> Option<&Composition> {
        self.comp.as_ref()
    }
}

/// An observation from Python: `state` (1-D float tensor) and optionally
/// `image` (`uint8` tensor `[H, W, 3]`).
pub fn observation(state: &Tensor, image: Option<&Tensor>) -> Result<Observation, Raise> {
    let state = values::<f32>(state, "state")?;
    let image = match image {
        None => None,
        Some(t) => {
            let s = t.size();
            if s.len() != 3 || s[2] != 3 || t.kind() != Kind::Uint8 {
                return Err(Raise(crate::error::ShapeError::new_err(format!(
                    "shape mismatch for image: expected a uint8 tensor [H, W, 3], found {:?} {:?}",
                    t.kind(),
                    s
                ))));
            }
            let data = Vec::<u8>::try_from(&t.to_device(Device::Cpu).contiguous().view(-1))?;
            Some(RgbFrame::new(s[1] as u32, s[0] as u32, data)?)
        }
    };
    Ok(Observation {
        state,
        image,
        points: None,
    })
}

/// An observation as a dict of tensors: `state` float32 `[S]`, and `image`
/// uint8 `[H, W, 3]` / `points` float32 `[P, 3]` when present.
pub fn observation_dict<'py>(py: Python<'py>, o: &Observation) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("state", to_py(py, tensor_of(&o.state))?)?;
    if let Some(f) = &o.image {
        let t = Tensor::from_slice(&f.data).view([f.height as i64, f.width as i64, 3]);
        d.set_item("image", to_py(py, t)?)?;
    }
    if let Some(p) = &o.points {
        let flat: Vec<f32> = p.points.iter().flatten().copied().collect();
        d.set_item(
            "points",
            to_py(py, Tensor::from_slice(&flat).view([-1, 3]))?,
        )?;
    }
    Ok(d)
}

/// Locks an object's state (an error, not a panic, if an earlier call panicked inside it).
pub fn lock<T>(m: &Mutex<T>) -> Result<MutexGuard<'_, T>, Raise> {
    m.lock().map_err(|_| {
        Raise(invalid(
            "object",
            "unusable: an earlier call panicked inside it; build a new one",
        ))
    })
}
