//! `vadf.data`'s native side: any registered dataset (sim expert demos,
//! Diffusion Policy zarr, LeRobot) loaded as torch tensors.
use std::path::PathBuf;
use std::sync::Mutex;

use pyo3::prelude::*;
use pyo3::types::PyDict;
use tch::Tensor;
use vadf_api::{DemoTrace, EpisodeBuffer};
use vadf_runtime::Composition;

use crate::convert::{lock, to_py, Spec};
use crate::error::{api_error, call, runtime_error, Raise};

/// A source of demonstrations; loaded once, on first use.
#[pyclass(module = "vadf._native")]
pub struct Dataset {
    describe: String,
    /// The source and, once loaded, its episodes.
    inner: Mutex<(Box<dyn vadf_api::Dataset>, Option<EpisodeBuffer>)>,
}

impl Dataset {
    /// The `[dataset]` of a config.
    pub fn from_composition(comp: &Composition) -> PyResult<Dataset> {
        let ctx = comp.context("dataset").map_err(runtime_error)?;
        let table = comp.require("dataset", "planning").map_err(runtime_error)?;
        let inner = comp
            .registry
            .build_dataset(&ctx, table)
            .map_err(api_error)?;
        Ok(Dataset::wrap(inner))
    }

    fn wrap(inner: Box<dyn vadf_api::Dataset>) -> Dataset {
        Dataset {
            describe: inner.describe(),
            inner: Mutex::new((inner, None)),
        }
    }

    /// Runs `f` on the loaded episodes (loading them the first time).
    fn with_buffer<T: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&dyn vadf_api::Dataset, &EpisodeBuffer) -> T + Send,
    ) -> PyResult<T> {
        call(py, "Dataset.load", || -> Result<T, Raise> {
            let mut g = lock(&self.inner)?;
            let (source, buffer) = &mut *g;
            if buffer.is_none() {
                *buffer = Some(source.load()?);
            }
            Ok(f(source.as_ref(), buffer.as_ref().expect("loaded above")))
        })
    }

    /// The first `n` episodes as an oracle sees them.
    pub fn demos(&self, py: Python<'_>, n: usize) -> PyResult<Vec<DemoTrace>> {
        self.with_buffer(py, |source, b| {
            (0..n.min(b.n_episodes()))
                .map(|i| source.demo(b, i))
                .collect()
        })
    }
}

#[pymethods]
impl Dataset {
    #[new]
    #[pyo3(signature = (table=None, config=None, key="dataset", overrides=vec![], seed=None, root=None))]
    fn new(
        table: Option<&Bound<'_, PyDict>>,
        config: Option<PathBuf>,
        key: &str,
        overrides: Vec<String>,
        seed: Option<u64>,
        root: Option<PathBuf>,
    ) -> PyResult<Self> {
        let spec = Spec::new(table, config, overrides, key, None, seed, root)?;
        Ok(Dataset::wrap(
            spec.build(|ctx, t| ctx.registry.build_dataset(ctx, t))?,
        ))
    }

    /// Where the data comes from.
    fn describe(&self) -> &str {
        &self.describe
    }

    /// Every episode: `state` float32 `[T, S]`, `action` float32 `[T, A]`,
    /// `episode_ends` int64 `[E]` (exclusive ends, Diffusion Policy's
    /// `meta/episode_ends`), and `image` uint8 `[T, H, W, 3]` when it has frames.
    fn load<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (state, action, ends, frames) = self.with_buffer(py, |_, b| {
            let t = b.len() as i64;
            let state = Tensor::from_slice(&b.state).view([t, b.state_dim as i64]);
            let action = Tensor::from_slice(&b.action).view([t, b.action_dim as i64]);
            let ends: Vec<i64> = b.episode_ends.iter().map(|&e| e as i64).collect();
            let frames = b.frames.as_ref().and_then(|f| {
                let first = f.first()?;
                let flat: Vec<u8> = f.iter().flat_map(|x| x.data.iter().copied()).collect();
                Some(Tensor::from_slice(&flat).view([
                    t,
                    first.height as i64,
                    first.width as i64,
                    3,
                ]))
            });
            (state, action, Tensor::from_slice(&ends), frames)
        })?;
        let d = PyDict::new(py);
        d.set_item("state", to_py(py, state)?)?;
        d.set_item("action", to_py(py, action)?)?;
        d.set_item("episode_ends", to_py(py, ends)?)?;
        if let Some(f) = frames {
            d.set_item("image", to_py(py, f)?)?;
        }
        Ok(d)
    }
}
