//! `vadf.Robot`'s native side: any registered robot (the native sim, the
//! gym bridge, ARX5) driven step by step from Python; safe-stopped when the
//! object goes away.
use std::path::PathBuf;
use std::sync::Mutex;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::convert::{lock, observation_dict, values, Spec, TensorArg};
use crate::error::{call, Raise};

/// A robot or simulator.
#[pyclass(module = "vadf._native")]
pub struct Robot {
    kind: String,
    spec: vadf_api::RobotSpec,
    inner: Mutex<Box<dyn vadf_api::RobotIo>>,
}

#[pymethods]
impl Robot {
    #[new]
    #[pyo3(signature = (table=None, config=None, key="robot", overrides=vec![], seed=None, root=None))]
    fn new(
        py: Python<'_>,
        table: Option<&Bound<'_, PyDict>>,
        config: Option<PathBuf>,
        key: &str,
        overrides: Vec<String>,
        seed: Option<u64>,
        root: Option<PathBuf>,
    ) -> PyResult<Self> {
        let spec = Spec::new(table, config, overrides, key, None, seed, root)?;
        let (kind, robot) = call(py, "Robot", || -> Result<_, Raise> {
            Ok(spec.build(|ctx, t| Ok((ctx.kind_of(t)?, ctx.registry.build_robot(ctx, t)?)))?)
        })?;
        Ok(Robot {
            kind,
            spec: robot.spec().clone(),
            inner: Mutex::new(robot),
        })
    }

    /// The plugin's name.
    #[getter]
    fn kind(&self) -> &str {
        &self.kind
    }

    /// Dimensions, rate and limits: `name`, `state_dim`, `action_dim`,
    /// `control_hz`, `action_low`, `action_high`, `max_steps`, `frame_size`
    /// (`[height, width]` or None), `physical`.
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = &self.spec;
        let d = PyDict::new(py);
        d.set_item("name", &s.name)?;
        d.set_item("state_dim", s.state_dim)?;
        d.set_item("action_dim", s.action_dim)?;
        d.set_item("control_hz", s.control_hz)?;
        d.set_item("action_low", s.action_low.clone())?;
        d.set_item("action_high", s.action_high.clone())?;
        d.set_item("max_steps", s.max_steps)?;
        d.set_item("frame_size", s.frame_size)?;
        d.set_item("physical", s.physical)?;
        Ok(d)
    }

    /// Starts an episode; the same seed gives the same initial state.
    fn reset<'py>(&self, py: Python<'py>, seed: u64) -> PyResult<Bound<'py, PyDict>> {
        let obs = call(py, "reset", || -> Result<_, Raise> {
            Ok(lock(&self.inner)?.reset(seed)?)
        })?;
        observation_dict(py, &obs)
    }

    /// Applies one action (robot units): `(observation, reward, done,
    /// success, true_stage)` (`true_stage`: the sim's ground-truth stage index, else None).
    #[allow(clippy::type_complexity)]
    fn act<'py>(
        &self,
        py: Python<'py>,
        action: TensorArg,
    ) -> PyResult<(Bound<'py, PyDict>, f32, bool, bool, Option<usize>)> {
        let a = values::<f32>(&action, "action").map_err(|e| e.0)?;
        if a.len() != self.spec.action_dim {
            return Err(crate::error::ShapeError::new_err(format!(
                "shape mismatch for action: expected [{}], found [{}]",
                self.spec.action_dim,
                a.len()
            )));
        }
        let out = call(py, "act", || -> Result<_, Raise> {
            Ok(lock(&self.inner)?.act(&a)?)
        })?;
        Ok((
            observation_dict(py, &out.observation)?,
            out.reward,
            out.done,
            out.success,
            out.true_stage,
        ))
    }

    /// Brings the robot to a safe, non-moving state.
    fn safe_stop(&self, py: Python<'_>) -> PyResult<()> {
        call(py, "safe_stop", || -> Result<_, Raise> {
            Ok(lock(&self.inner)?.safe_stop()?)
        })
    }
}

impl Drop for Robot {
    fn drop(&mut self) {
        if let Ok(r) = self.inner.get_mut() {
            if let Err(e) = r.safe_stop() {
                // a destructor cannot raise: the last resort is stderr
                eprintln!("vadf: safe_stop of {} on drop failed: {e}", self.spec.name);
            }
        }
    }
}
