//! The worker's answers, decoded and checked: every function takes what came
//! over the pipe (an answer line or its `ok` value) and returns a typed value
//! or a [`GymError::Protocol`] naming what was wrong. Nothing here trusts the
//! worker: sizes are checked against what the env declared, frames against
//! their pixel count, numbers against their type.
use base64::Engine as _;
use serde::Deserialize;
use serde_json::Value;
use vadf_api::text::excerpt;
use vadf_api::{Observation, RgbFrame, RobotSpec};

use crate::{GResult, GymError, GymParams, PROTOCOL_VERSION};

/// What `hello` reports.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct WorkerInfo {
    /// Protocol version of the worker.
    pub protocol: u64,
    /// Python version.
    pub python: String,
    /// gymnasium version.
    pub gymnasium: String,
    /// numpy version.
    pub numpy: String,
    /// Worker process id.
    pub pid: u32,
}

#[derive(Debug, Deserialize)]
struct MakeInfo {
    obs_dim: usize,
    action_dim: usize,
    action_low: Vec<Option<f64>>,
    action_high: Vec<Option<f64>>,
    max_episode_steps: Option<usize>,
    render_fps: Option<f64>,
}

/// What a `step` answer says besides the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepFlags {
    /// The env's reward (NaN when it sent none).
    pub reward: f32,
    /// `terminated || truncated`.
    pub ended: bool,
    /// The `success_key` info flag.
    pub success: bool,
}

/// One answer line: `{"ok": ...}` gives its value, `{"error": ...}` a
/// [`GymError::Remote`] for `cmd`.
pub fn answer(cmd: &str, line: &[u8]) -> GResult<Value> {
    let v: Value = serde_json::from_slice(line).map_err(|e| {
        GymError::Protocol(format!(
            "answer to `{cmd}` is not JSON ({e}): {}",
            excerpt(String::from_utf8_lossy(line).trim())
        ))
    })?;
    if let Some(err) = v.get("error") {
        let message = err.as_str().map(str::to_string).unwrap_or(err.to_string());
        if let Some(tb) = v.get("traceback").and_then(Value::as_str) {
            tracing::debug!(target: "vadf_gym::worker", "{tb}");
        }
        return Err(GymError::Remote {
            cmd: cmd.into(),
            message,
        });
    }
    v.get("ok").cloned().ok_or_else(|| {
        GymError::Protocol(format!("answer to `{cmd}` has neither `ok` nor `error`"))
    })
}

/// The `hello` answer, with the protocol version checked.
pub fn hello(v: Value) -> GResult<WorkerInfo> {
    let info: WorkerInfo =
        serde_json::from_value(v).map_err(|e| GymError::Protocol(format!("hello: {e}")))?;
    if info.protocol != PROTOCOL_VERSION {
        return Err(GymError::Protocol(format!(
            "worker speaks protocol {}, this vadf-gym speaks {PROTOCOL_VERSION}; use the worker script shipped with this build",
            info.protocol
        )));
    }
    Ok(info)
}

/// The robot spec from the `make` answer and the config (the config's
/// `name`, `control_hz` and `max_steps` win over the env's metadata).
pub fn spec(p: &GymParams, v: Value) -> GResult<RobotSpec> {
    let m: MakeInfo =
        serde_json::from_value(v).map_err(|e| GymError::Protocol(format!("make: {e}")))?;
    if m.action_low.len() != m.action_dim || m.action_high.len() != m.action_dim {
        return Err(GymError::Protocol(format!(
            "make: the action space has {} dimensions but {} low and {} high bounds",
            m.action_dim,
            m.action_low.len(),
            m.action_high.len()
        )));
    }
    let lim = |v: &[Option<f64>], inf: f32| -> Vec<f32> {
        v.iter()
            .map(|x| x.map(|f| f as f32).unwrap_or(inf))
            .collect()
    };
    let control_hz = p.control_hz.or(m.render_fps).unwrap_or(10.0);
    if !(control_hz.is_finite() && control_hz > 0.0) {
        return Err(GymError::Protocol(format!(
            "make: render_fps {control_hz} is not a positive rate; set `control_hz` in the robot table"
        )));
    }
    Ok(RobotSpec {
        name: p.name.clone().unwrap_or_else(|| p.env_id.clone()),
        state_dim: m.obs_dim,
        action_dim: m.action_dim,
        control_hz,
        action_low: lim(&m.action_low, f32::NEG_INFINITY),
        action_high: lim(&m.action_high, f32::INFINITY),
        max_steps: p.max_steps.or(m.max_episode_steps).unwrap_or(1000).max(1),
        frame_size: None,
        physical: false,
    })
}

/// The `obs` of a `reset`/`step` answer: `state_dim` numbers (`null` is NaN).
pub fn observation(v: &Value, state_dim: usize) -> GResult<Observation> {
    let arr = v["obs"]
        .as_array()
        .ok_or_else(|| GymError::Protocol("obs is not a list".into()))?;
    if arr.len() != state_dim {
        return Err(GymError::Protocol(format!(
            "observation has {} values, the env's space declares {state_dim}",
            arr.len()
        )));
    }
    let state = arr
        .iter()
        .map(|x| match x {
            Value::Null => Ok(f32::NAN),
            x => x
                .as_f64()
                .map(|f| f as f32)
                .ok_or_else(|| GymError::Protocol(format!("obs holds a non-number {x}"))),
        })
        .collect::<GResult<Vec<f32>>>()?;
    Ok(Observation {
        state,
        image: None,
        points: None,
    })
}

/// The `render` answer: `width` × `height` RGB pixels as base64.
pub fn frame(v: &Value) -> GResult<RgbFrame> {
    let dim = |key: &str| -> GResult<u32> {
        v[key]
            .as_u64()
            .and_then(|d| u32::try_from(d).ok())
            .ok_or_else(|| {
                GymError::Protocol(format!("render: `{key}` is not a pixel count: {}", v[key]))
            })
    };
    let (w, h) = (dim("width")?, dim("height")?);
    let rgb = v["rgb"]
        .as_str()
        .ok_or_else(|| GymError::Protocol("render: `rgb` is not a base64 string".into()))?;
    let expected = (w as u64) * (h as u64) * 3;
    // base64 is 4 characters per 3 bytes: refuse before decoding a mismatch.
    if (rgb.len() as u64) / 4 * 3 > expected + 3 {
        return Err(GymError::Protocol(format!(
            "render: {} base64 characters for a {w}x{h} frame ({expected} bytes)",
            rgb.len()
        )));
    }
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(rgb)
        .map_err(|e| GymError::Protocol(format!("render: bad base64: {e}")))?;
    RgbFrame::new(w, h, bytes).map_err(|e| GymError::Protocol(format!("render: {e}")))
}

/// The flags of a `step` answer; `success_key` names the info flag of success.
pub fn step_flags(v: &Value, success_key: Option<&str>) -> StepFlags {
    let flag = |x: Option<&Value>| x.and_then(Value::as_bool).unwrap_or(false);
    StepFlags {
        reward: v["reward"].as_f64().unwrap_or(f64::NAN) as f32,
        ended: flag(v.get("terminated")) || flag(v.get("truncated")),
        success: flag(success_key.and_then(|k| v["info"].get(k))),
    }
}
