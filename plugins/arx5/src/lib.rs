//! # vadf-arx5
//!
//! The ARX5 arm as a [`RobotIo`] (`kind = "arx5"`). A small Python sidecar
//! (`sidecar/arx5_sidecar.py`, on `arx5-interface` from PyPI) owns the SDK
//! controller and serves a versioned JSON-lines protocol over loopback TCP;
//! this crate starts it (or connects to a running one), commands it in joint
//! or Cartesian space at the configured control rate, and reads frames from a
//! camera source. The sidecar has a `hardware` backend (CAN) and a `sim`
//! backend (no hardware, the SDK's own limits and kinematics) for tests.
//!
//! Safety is applied on both sides: NaN/inf refused, targets clipped to the
//! joint/gripper (or workspace) limits, per-step jumps capped; the sidecar's
//! watchdog damps the arm after at most 200 ms without a command; dropping
//! the robot, Ctrl-C and the sidecar's shutdown damp it too; the SDK's
//! emergency state is an error and is never retried.
#![warn(missing_docs)]

pub mod camera;
mod error;
pub mod protocol;
pub mod safety;
pub mod sidecar;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::Deserialize;
use serde_json::{json, Value};
use vadf_api::{
    BuildContext, Constructor, Observation, PluginEntry, Result, RgbFrame, RobotIo, RobotSpec,
    StepOutcome, VadfError,
};

pub use error::Arx5Error;
use protocol::{ArmState, Conn, Hello, Role};
use safety::{finite_action, StepLimits};
use sidecar::SidecarProcess;

use camera::CameraSource;

/// Which sidecar backend drives the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// No hardware: the sidecar integrates joints under the SDK's limits.
    #[default]
    Sim,
    /// The real arm on `can_interface`.
    Hardware,
}

impl Backend {
    fn as_str(self) -> &'static str {
        match self {
            Backend::Sim => "sim",
            Backend::Hardware => "hardware",
        }
    }
}

/// What an action means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ActionMode {
    /// `[q_1 .. q_dof, gripper]`: joint position targets (rad) and opening (m).
    #[default]
    Joint,
    /// `[x, y, z, roll, pitch, yaw, gripper]`: end-effector pose target in
    /// the base frame (m, rad) and opening (m).
    Cartesian,
}

/// One piece of the observation state vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateField {
    /// Joint positions (dof values).
    JointPos,
    /// Joint velocities (dof values).
    JointVel,
    /// Joint torques (dof values).
    JointTorque,
    /// Gripper opening (1 value).
    GripperPos,
    /// Gripper speed (1 value).
    GripperVel,
    /// End-effector pose xyz + rpy (6 values).
    EefPose,
}

impl StateField {
    fn len(self, dof: usize) -> usize {
        match self {
            StateField::JointPos | StateField::JointVel | StateField::JointTorque => dof,
            StateField::GripperPos | StateField::GripperVel => 1,
            StateField::EefPose => 6,
        }
    }

    fn extend(self, s: &ArmState, out: &mut Vec<f32>) {
        let f = |v: &[f64], out: &mut Vec<f32>| out.extend(v.iter().map(|&x| x as f32));
        match self {
            StateField::JointPos => f(&s.joint_pos, out),
            StateField::JointVel => f(&s.joint_vel, out),
            StateField::JointTorque => f(&s.joint_torque, out),
            StateField::GripperPos => out.push(s.gripper_pos as f32),
            StateField::GripperVel => out.push(s.gripper_vel as f32),
            StateField::EefPose => f(&s.eef_pose, out),
        }
    }
}

/// Which camera feeds `frame()` (and observations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraKind {
    /// A V4L2/UVC device (`device`, `width`, `height`, `fps`, `fourcc`);
    /// needs the `v4l2` cargo feature.
    V4l2,
    /// Recorded frames (`path`: a folder of PNG/JPEG files or one file).
    Replay,
}

/// `[robot.camera]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraParams {
    /// Source kind.
    pub kind: CameraKind,
    /// V4L2 device path (default `/dev/video0`).
    #[serde(default)]
    pub device: Option<String>,
    /// V4L2 capture width (default 640).
    #[serde(default)]
    pub width: Option<u32>,
    /// V4L2 capture height (default 480).
    #[serde(default)]
    pub height: Option<u32>,
    /// V4L2 frame rate (default 30).
    #[serde(default)]
    pub fps: Option<u32>,
    /// V4L2 pixel format, `YUYV` (default) or `MJPG`.
    #[serde(default)]
    pub fourcc: Option<String>,
    /// Replay folder or file, relative to the config file.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Replay: start over after the last frame (default) or hold it.
    #[serde(default = "yes")]
    pub looped: bool,
    /// Put the frame into every observation's `image` (default true).
    #[serde(default = "yes")]
    pub in_observation: bool,
}

fn yes() -> bool {
    true
}

/// The `arx5` robot's TOML table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arx5Params {
    /// `sim` (default) or `hardware`.
    #[serde(default)]
    pub backend: Backend,
    /// Robot model known to the SDK (`X5`, `L5`, ...).
    #[serde(default = "default_model")]
    pub model: String,
    /// CAN interface for the hardware backend (`can0`, or `en*` for EtherCAT-CAN).
    #[serde(default = "default_can")]
    pub can_interface: String,
    /// Connect to a running sidecar (`127.0.0.1:PORT`) instead of starting one;
    /// the backend and sidecar-side limits are then the running sidecar's.
    #[serde(default)]
    pub connect: Option<String>,
    /// Python interpreter with arx5-interface (default: `$VADF_ARX5_PYTHON`,
    /// `$VIRTUAL_ENV/bin/python3`, `python3`).
    #[serde(default)]
    pub python: Option<PathBuf>,
    /// Sidecar script (default: the copy embedded in this crate).
    #[serde(default)]
    pub sidecar_script: Option<PathBuf>,
    /// `joint` (default) or `cartesian`.
    #[serde(default)]
    pub action_mode: ActionMode,
    /// Control rate, Hz: `act` blocks until the period has passed.
    #[serde(default = "default_hz")]
    pub control_hz: f64,
    /// Steps per episode.
    #[serde(default = "default_max_steps")]
    pub max_steps: usize,
    /// Sidecar watchdog deadline, ms (at most 200).
    #[serde(default = "default_watchdog")]
    pub watchdog_ms: f64,
    /// While the client is busy between actions (inference), a heartbeat
    /// keeps the arm holding its target for at most this long after the last
    /// call; then the watchdog damps it. 0 disables the heartbeat.
    #[serde(default = "default_hold")]
    pub hold_timeout_s: f64,
    /// Largest joint target change per action, rad.
    #[serde(default = "default_joint_step")]
    pub max_joint_step: f64,
    /// Largest gripper target change per action, m.
    #[serde(default = "default_gripper_step")]
    pub max_gripper_step: f64,
    /// Largest end-effector translation per action, m (Cartesian mode).
    #[serde(default = "default_eef_m")]
    pub max_eef_step_m: f64,
    /// Largest end-effector rotation per action, rad (Cartesian mode).
    #[serde(default = "default_eef_rad")]
    pub max_eef_step_rad: f64,
    /// kp = SDK default kp × this (hardware; start low on a new set-up).
    #[serde(default = "default_gain")]
    pub gain_scale: f64,
    /// Tighter joint limits than the SDK's (lower bound per joint), rad.
    #[serde(default)]
    pub joint_pos_min: Option<Vec<f64>>,
    /// Tighter joint limits than the SDK's (upper bound per joint), rad.
    #[serde(default)]
    pub joint_pos_max: Option<Vec<f64>>,
    /// Cartesian workspace lower corner `[x, y, z, roll, pitch, yaw]`.
    #[serde(default = "default_ws_low")]
    pub workspace_low: [f64; 6],
    /// Cartesian workspace upper corner `[x, y, z, roll, pitch, yaw]`.
    #[serde(default = "default_ws_high")]
    pub workspace_high: [f64; 6],
    /// Observation state layout (default `joint_pos, gripper_pos` in joint
    /// mode, `eef_pose, gripper_pos` in Cartesian mode).
    #[serde(default)]
    pub state: Option<Vec<StateField>>,
    /// Reply timeout for commands, s: a dead sidecar is an error, never a hang.
    #[serde(default = "default_io_timeout")]
    pub io_timeout_s: f64,
    /// Reply timeout for `reset` (homing), s.
    #[serde(default = "default_reset_timeout")]
    pub reset_timeout_s: f64,
    /// How long to wait for a started sidecar to listen, s.
    #[serde(default = "default_startup")]
    pub startup_timeout_s: f64,
    /// Sim backend only: joint position the simulated arm starts in.
    #[serde(default)]
    pub sim_initial_joint_pos: Option<Vec<f64>>,
    /// Camera source for `frame()`.
    #[serde(default)]
    pub camera: Option<CameraParams>,
}

fn default_model() -> String {
    "X5".into()
}
fn default_can() -> String {
    "can0".into()
}
fn default_hz() -> f64 {
    10.0
}
fn default_max_steps() -> usize {
    300
}
fn default_watchdog() -> f64 {
    200.0
}
fn default_hold() -> f64 {
    1.0
}
fn default_joint_step() -> f64 {
    0.2
}
fn default_gripper_step() -> f64 {
    0.02
}
fn default_eef_m() -> f64 {
    0.03
}
fn default_eef_rad() -> f64 {
    0.15
}
fn default_gain() -> f64 {
    1.0
}
fn default_ws_low() -> [f64; 6] {
    let p = std::f64::consts::PI;
    [0.0, -0.5, -0.1, -p, -p, -p]
}
fn default_ws_high() -> [f64; 6] {
    let p = std::f64::consts::PI;
    [0.7, 0.5, 0.7, p, p, p]
}
fn default_io_timeout() -> f64 {
    2.0
}
fn default_reset_timeout() -> f64 {
    20.0
}
fn default_startup() -> f64 {
    30.0
}

impl Default for Arx5Params {
    fn default() -> Self {
        serde_json::from_value(json!({})).expect("every field has a default")
    }
}

impl Arx5Params {
    /// Range and consistency checks; `Err((key, message))`.
    pub fn check(&self) -> std::result::Result<(), (String, String)> {
        let bad = |k: &str, m: String| Err((k.to_string(), m));
        let range = |k: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err((
                    k.to_string(),
                    format!("{v} is out of range; valid: {lo} ..= {hi}"),
                ))
            }
        };
        range("control_hz", self.control_hz, 1.0, 500.0)?;
        range("watchdog_ms", self.watchdog_ms, 10.0, 200.0)?;
        range("hold_timeout_s", self.hold_timeout_s, 0.0, 10.0)?;
        range("max_joint_step", self.max_joint_step, 1e-4, 1.0)?;
        range("max_gripper_step", self.max_gripper_step, 1e-4, 0.088)?;
        range("max_eef_step_m", self.max_eef_step_m, 1e-4, 0.2)?;
        range("max_eef_step_rad", self.max_eef_step_rad, 1e-4, 1.0)?;
        range("gain_scale", self.gain_scale, 0.01, 1.0)?;
        range("io_timeout_s", self.io_timeout_s, 0.05, 60.0)?;
        range("reset_timeout_s", self.reset_timeout_s, 0.5, 120.0)?;
        range("startup_timeout_s", self.startup_timeout_s, 0.5, 300.0)?;
        if self.max_steps == 0 {
            return bad("max_steps", "must be at least 1".into());
        }
        for i in 0..6 {
            if !(self.workspace_low[i] < self.workspace_high[i]) {
                return bad(
                    "workspace_low",
                    format!(
                        "workspace_low[{i}] = {} must be below workspace_high[{i}] = {}",
                        self.workspace_low[i], self.workspace_high[i]
                    ),
                );
            }
        }
        if let Some(s) = &self.state {
            if s.is_empty() {
                return bad("state", "list at least one field (joint_pos, joint_vel, joint_torque, gripper_pos, gripper_vel, eef_pose)".into());
            }
        }
        if self.sim_initial_joint_pos.is_some()
            && (self.backend != Backend::Sim || self.connect.is_some())
        {
            return bad(
                "sim_initial_joint_pos",
                "only applies to a sidecar this client starts with backend = \"sim\"".into(),
            );
        }
        if let (Some(a), Some(b)) = (&self.joint_pos_min, &self.joint_pos_max) {
            if a.len() != b.len() {
                return bad(
                    "joint_pos_max",
                    format!("{} values but joint_pos_min has {}", b.len(), a.len()),
                );
            }
        }
        if let Some(addr) = &self.connect {
            if addr.parse::<std::net::SocketAddr>().is_err() {
                return bad(
                    "connect",
                    format!("`{addr}` is not `IP:PORT` (e.g. \"127.0.0.1:5555\")"),
                );
            }
        }
        if let Some(c) = &self.camera {
            match c.kind {
                CameraKind::Replay => {
                    if c.path.is_none() {
                        return bad("camera.path", "a replay camera needs `path` (a folder of PNG/JPEG frames or one image)".into());
                    }
                    if c.device.is_some()
                        || c.width.is_some()
                        || c.height.is_some()
                        || c.fps.is_some()
                        || c.fourcc.is_some()
                    {
                        return bad(
                            "camera",
                            "device/width/height/fps/fourcc only apply to kind = \"v4l2\"".into(),
                        );
                    }
                }
                CameraKind::V4l2 => {
                    if c.path.is_some() {
                        return bad(
                            "camera.path",
                            "only applies to kind = \"replay\"; use `device` for v4l2".into(),
                        );
                    }
                    if let Some(f) = &c.fourcc {
                        if f != "YUYV" && f != "MJPG" {
                            return bad("camera.fourcc", format!("`{f}`; valid: YUYV, MJPG"));
                        }
                    }
                    if !cfg!(feature = "v4l2") {
                        return bad("camera.kind", "v4l2 cameras need vadf-arx5 built with the `v4l2` cargo feature (`cargo build --features vadf-arx5/v4l2`, needs libclang); use kind = \"replay\" otherwise".into());
                    }
                }
            }
        }
        Ok(())
    }

    /// Arguments for a sidecar this client starts.
    pub fn sidecar_args(&self) -> Vec<String> {
        let mut a = vec![
            "--backend".into(),
            self.backend.as_str().into(),
            "--model".into(),
            self.model.clone(),
            "--can".into(),
            self.can_interface.clone(),
            "--watchdog-ms".into(),
            self.watchdog_ms.to_string(),
            "--max-joint-step".into(),
            self.max_joint_step.to_string(),
            "--max-gripper-step".into(),
            self.max_gripper_step.to_string(),
            "--max-eef-step-m".into(),
            self.max_eef_step_m.to_string(),
            "--max-eef-step-rad".into(),
            self.max_eef_step_rad.to_string(),
            "--gain-scale".into(),
            self.gain_scale.to_string(),
            "--reset-timeout-s".into(),
            self.reset_timeout_s.to_string(),
        ];
        if let Some(q) = &self.sim_initial_joint_pos {
            a.push("--sim-initial-joint-pos".into());
            a.extend(q.iter().map(|x| x.to_string()));
        }
        a
    }
}

struct Heartbeat {
    stop: Arc<AtomicBool>,
    armed: Arc<AtomicBool>,
    last_call: Arc<Mutex<Instant>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    fn start(conn: Arc<Mutex<Conn>>, period: Duration, hold: Duration) -> Heartbeat {
        let stop = Arc::new(AtomicBool::new(false));
        let armed = Arc::new(AtomicBool::new(false));
        let last_call = Arc::new(Mutex::new(Instant::now()));
        let (s, a, l) = (stop.clone(), armed.clone(), last_call.clone());
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                std::thread::sleep(period);
                if !a.load(Ordering::Relaxed) {
                    continue;
                }
                let idle = l.lock().unwrap_or_else(|p| p.into_inner()).elapsed();
                if idle > hold {
                    // The client stopped calling: let the watchdog damp the arm.
                    continue;
                }
                let mut c = conn.lock().unwrap_or_else(|p| p.into_inner());
                match c.request("heartbeat", Value::Null) {
                    Ok(v) if v.get("mode").and_then(Value::as_str) == Some("position") => {}
                    // Damping, emergency or a lost sidecar: stop; the next call reports it.
                    _ => a.store(false, Ordering::Relaxed),
                }
            }
        });
        Heartbeat {
            stop,
            armed,
            last_call,
            thread: Some(thread),
        }
    }

    fn touch(&self) {
        *self.last_call.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
    }

    fn arm(&self, on: bool) {
        self.touch();
        self.armed.store(on, Ordering::Relaxed);
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The ARX5 arm (or its simulation) behind the sidecar.
pub struct Arx5Robot {
    params: Arx5Params,
    spec: RobotSpec,
    hello: Hello,
    conn: Arc<Mutex<Conn>>,
    heartbeat: Option<Heartbeat>,
    process: Option<SidecarProcess>,
    camera: Option<Box<dyn CameraSource>>,
    state_fields: Vec<StateField>,
    joint_limits: StepLimits,
    eef_limits: StepLimits,
    last_target: Option<Vec<f64>>,
    step: usize,
    next_tick: Instant,
    emergency: Option<String>,
}

impl Arx5Robot {
    /// Starts (or connects to) the sidecar and checks versions and limits.
    /// Relative paths in `params` are taken relative to `base_dir`.
    pub fn start(params: Arx5Params, base_dir: &Path) -> Result<Arx5Robot> {
        params
            .check()
            .map_err(|(k, m)| VadfError::invalid(format!("arx5 `{k}`"), m))?;
        let io_timeout = Duration::from_secs_f64(params.io_timeout_s);
        let resolve = |p: &Path| {
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                base_dir.join(p)
            }
        };
        let camera: Option<Box<dyn CameraSource>> = match &params.camera {
            None => None,
            Some(c) => Some(open_camera(c, &resolve)?),
        };
        let (process, addr) = match &params.connect {
            Some(a) => (None, a.clone()),
            None => {
                let python = params
                    .python
                    .clone()
                    .unwrap_or_else(sidecar::default_python);
                let script = params.sidecar_script.as_deref().map(resolve);
                let p = SidecarProcess::spawn(
                    &python,
                    script.as_deref(),
                    &params.sidecar_args(),
                    Duration::from_secs_f64(params.startup_timeout_s),
                )?;
                let a = p.addr().to_string();
                (Some(p), a)
            }
        };
        let mut conn = Conn::connect(&addr, io_timeout)?;
        let hello = conn.hello(Role::Control)?;
        let dof = hello.joint_dof;
        let l = &hello.limits;
        let mut low = l.joint_pos_min.clone();
        let mut high = l.joint_pos_max.clone();
        for (key, user, sdk, is_min) in [
            (
                "joint_pos_min",
                &params.joint_pos_min,
                &l.joint_pos_min,
                true,
            ),
            (
                "joint_pos_max",
                &params.joint_pos_max,
                &l.joint_pos_max,
                false,
            ),
        ] {
            if let Some(u) = user {
                if u.len() != dof {
                    return Err(VadfError::invalid(
                        format!("arx5 `{key}`"),
                        format!(
                            "{} values, the {} has {dof} joints",
                            u.len(),
                            hello.robot_model
                        ),
                    ));
                }
                for i in 0..dof {
                    let inside = if is_min {
                        u[i] >= sdk[i]
                    } else {
                        u[i] <= sdk[i]
                    };
                    if !inside || !u[i].is_finite() {
                        return Err(VadfError::invalid(
                            format!("arx5 `{key}`"),
                            format!(
                                "{key}[{i}] = {} lies outside the SDK limit {} (limits can only be tightened)",
                                u[i], sdk[i]
                            ),
                        ));
                    }
                    if is_min {
                        low[i] = u[i];
                    } else {
                        high[i] = u[i];
                    }
                }
            }
        }
        if let Some(i) = (0..dof).find(|&i| low[i] >= high[i]) {
            return Err(VadfError::invalid(
                "arx5 `joint_pos_min`",
                format!(
                    "joint {i}: lower limit {} is not below upper limit {}",
                    low[i], high[i]
                ),
            ));
        }
        low.push(0.0);
        high.push(l.gripper_width);
        let mut step = vec![params.max_joint_step; dof];
        step.push(params.max_gripper_step);
        let joint_limits = StepLimits {
            low,
            high,
            max_step: step,
        };
        let mut el = params.workspace_low.to_vec();
        let mut eh = params.workspace_high.to_vec();
        el.push(0.0);
        eh.push(l.gripper_width);
        let mut es = vec![params.max_eef_step_m; 3];
        es.extend([params.max_eef_step_rad; 3]);
        es.push(params.max_gripper_step);
        let eef_limits = StepLimits {
            low: el,
            high: eh,
            max_step: es,
        };
        let state_fields = params
            .state
            .clone()
            .unwrap_or_else(|| match params.action_mode {
                ActionMode::Joint => vec![StateField::JointPos, StateField::GripperPos],
                ActionMode::Cartesian => vec![StateField::EefPose, StateField::GripperPos],
            });
        let state_dim = state_fields.iter().map(|f| f.len(dof)).sum();
        let (action_low, action_high) = match params.action_mode {
            ActionMode::Joint => (&joint_limits.low, &joint_limits.high),
            ActionMode::Cartesian => (&eef_limits.low, &eef_limits.high),
        };
        let action_dim = action_low.len();
        let spec = RobotSpec {
            name: format!("arx5-{}-{}", hello.robot_model, hello.backend),
            state_dim,
            action_dim,
            control_hz: params.control_hz,
            action_low: action_low.iter().map(|&x| x as f32).collect(),
            action_high: action_high.iter().map(|&x| x as f32).collect(),
            max_steps: params.max_steps,
            frame_size: camera.as_ref().map(|c| c.size()),
        };
        tracing::info!(
            "arx5: {} backend, model {}, {}, sidecar {} at {addr}",
            hello.backend,
            hello.robot_model,
            hello.sdk,
            hello.sidecar
        );
        let conn = Arc::new(Mutex::new(conn));
        let heartbeat = (params.hold_timeout_s > 0.0).then(|| {
            Heartbeat::start(
                conn.clone(),
                Duration::from_secs_f64(hello.watchdog_ms.min(params.watchdog_ms) / 4000.0),
                Duration::from_secs_f64(params.hold_timeout_s),
            )
        });
        Ok(Arx5Robot {
            params,
            spec,
            hello,
            conn,
            heartbeat,
            process,
            camera,
            state_fields,
            joint_limits,
            eef_limits,
            last_target: None,
            step: 0,
            next_tick: Instant::now(),
            emergency: None,
        })
    }

    /// What the sidecar said in `hello` (versions, backend, limits).
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// The sidecar's address.
    pub fn sidecar_addr(&self) -> String {
        self.lock().addr().to_string()
    }

    /// Process id of the sidecar this robot started (None when connected).
    pub fn sidecar_pid(&self) -> Option<u32> {
        self.process.as_ref().map(|p| p.pid())
    }

    /// The sidecar's full state (mode, joints, watchdog counters).
    pub fn arm_state(&mut self) -> Result<ArmState> {
        let s = self.lock().state()?;
        Ok(s)
    }

    fn lock(&self) -> MutexGuard<'_, Conn> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn touch(&self) {
        if let Some(h) = &self.heartbeat {
            h.touch();
        }
    }

    fn disarm(&self) {
        if let Some(h) = &self.heartbeat {
            h.arm(false);
        }
    }

    fn check_mode(&mut self, s: &ArmState) -> Result<()> {
        match s.mode.as_str() {
            "position" => Ok(()),
            "emergency" => {
                self.disarm();
                self.emergency = Some(s.reason.clone());
                Err(Arx5Error::Emergency {
                    reason: s.reason.clone(),
                }
                .into())
            }
            _ => {
                self.disarm();
                Err(Arx5Error::Damping {
                    reason: s.reason.clone(),
                }
                .into())
            }
        }
    }

    fn observation(&mut self, s: &ArmState) -> Result<Observation> {
        let mut state = Vec::with_capacity(self.spec.state_dim);
        for f in &self.state_fields {
            f.extend(s, &mut state);
        }
        if state.len() != self.spec.state_dim {
            return Err(Arx5Error::BadReply {
                op: "get_state".into(),
                detail: format!(
                    "state has {} values, expected {}",
                    state.len(),
                    self.spec.state_dim
                ),
            }
            .into());
        }
        let image = match (&mut self.camera, &self.params.camera) {
            (Some(c), Some(p)) if p.in_observation => Some(c.frame(self.step)?),
            _ => None,
        };
        Ok(Observation {
            state,
            image,
            points: None,
        })
    }

    fn map_err(&mut self, e: Arx5Error) -> VadfError {
        match &e {
            Arx5Error::Emergency { reason } => {
                self.emergency = Some(reason.clone());
                self.disarm();
            }
            Arx5Error::Damping { .. } | Arx5Error::Lost { .. } => self.disarm(),
            _ => {}
        }
        e.into()
    }

    fn refuse_if_emergency(&self) -> Result<()> {
        match &self.emergency {
            Some(r) => Err(Arx5Error::Emergency { reason: r.clone() }.into()),
            None => Ok(()),
        }
    }
}

fn open_camera(
    c: &CameraParams,
    resolve: &dyn Fn(&Path) -> PathBuf,
) -> Result<Box<dyn CameraSource>> {
    match c.kind {
        CameraKind::Replay => {
            let p = resolve(c.path.as_deref().expect("checked"));
            Ok(Box::new(camera::ReplaySource::open(&p, c.looped)?))
        }
        #[cfg(feature = "v4l2")]
        CameraKind::V4l2 => Ok(Box::new(camera::V4l2Source::open(
            c.device.as_deref().unwrap_or("/dev/video0"),
            c.width.unwrap_or(640),
            c.height.unwrap_or(480),
            c.fps.unwrap_or(30),
            c.fourcc.as_deref().unwrap_or("YUYV"),
        )?)),
        #[cfg(not(feature = "v4l2"))]
        CameraKind::V4l2 => Err(VadfError::invalid(
            "arx5 camera",
            "v4l2 cameras need the `v4l2` cargo feature of vadf-arx5",
        )),
    }
}

impl RobotIo for Arx5Robot {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    /// Homes the arm (SDK `reset_to_home`) and starts an episode. The seed
    /// does not change a real arm's start: every episode starts at home.
    fn reset(&mut self, _seed: u64) -> Result<Observation> {
        self.refuse_if_emergency()?;
        self.disarm();
        let reset_timeout = Duration::from_secs_f64(self.params.reset_timeout_s);
        let io_timeout = Duration::from_secs_f64(self.params.io_timeout_s);
        let r = {
            let mut c = self.lock();
            c.set_timeout(reset_timeout)
                .and_then(|_| c.request("reset_to_home", Value::Null))
                .and_then(|v| {
                    c.set_timeout(io_timeout)?;
                    protocol::parse::<ArmState>("reset_to_home", v)
                })
        };
        let s = r.map_err(|e| self.map_err(e))?;
        self.check_mode(&s)?;
        let mut t = match self.params.action_mode {
            ActionMode::Joint => s.joint_pos.clone(),
            ActionMode::Cartesian => s.eef_pose.clone(),
        };
        t.push(s.gripper_pos);
        self.last_target = Some(t);
        self.step = 0;
        if let Some(h) = &self.heartbeat {
            h.arm(true);
        }
        self.next_tick = Instant::now();
        self.observation(&s)
    }

    fn observe(&mut self) -> Result<Observation> {
        self.touch();
        let s = {
            let r = self.lock().state();
            r.map_err(|e| self.map_err(e))?
        };
        self.observation(&s)
    }

    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        self.refuse_if_emergency()?;
        self.touch();
        let a = finite_action(action, self.spec.action_dim)?;
        let Some(prev) = self.last_target.clone() else {
            return Err(VadfError::invalid(
                "arx5 act",
                "the arm is not enabled: call reset first (it homes the arm and enables position control)",
            ));
        };
        let dof = self.hello.joint_dof;
        let (op, fields, target, clipped) = match self.params.action_mode {
            ActionMode::Joint => {
                let (t, c) = self.joint_limits.apply(&a, &prev);
                let f = json!({"pos": &t[..dof], "gripper": t[dof]});
                ("joint_cmd", f, t, c)
            }
            ActionMode::Cartesian => {
                // Rotations are capped along the shortest way round.
                let mut a = a;
                for i in 3..6 {
                    a[i] = prev[i] + safety::wrap_angle(a[i] - prev[i]);
                }
                let (mut t, c) = self.eef_limits.apply(&a, &prev);
                for x in &mut t[3..6] {
                    *x = safety::wrap_angle(*x);
                }
                let f = json!({"pose": &t[..6], "gripper": t[6]});
                ("eef_cmd", f, t, c)
            }
        };
        if clipped.limit || clipped.step {
            tracing::debug!(
                "arx5: action clipped (limit: {}, step: {})",
                clipped.limit,
                clipped.step
            );
        }
        let reply = {
            let r = self.lock().request(op, fields);
            r.map_err(|e| self.map_err(e))?
        };
        let mut new_target = target;
        match self.params.action_mode {
            ActionMode::Joint => {
                // The sidecar's own clipping is authoritative.
                if let Some(applied) = reply.get("applied").and_then(Value::as_array) {
                    for (i, v) in applied.iter().enumerate().take(dof) {
                        if let Some(x) = v.as_f64() {
                            new_target[i] = x;
                        }
                    }
                }
                if let Some(g) = reply.get("gripper").and_then(Value::as_f64) {
                    new_target[dof] = g;
                }
            }
            ActionMode::Cartesian => {
                if reply.get("applied").map(Value::is_null).unwrap_or(true) {
                    let ik = reply.get("ik").and_then(|v| v.as_str()).unwrap_or("?");
                    tracing::warn!(
                        "arx5: no inverse-kinematics solution ({ik}); the arm holds its previous target"
                    );
                    new_target = prev;
                } else if let Some(p) = reply.get("pose").and_then(Value::as_array) {
                    for (i, v) in p.iter().enumerate().take(6) {
                        if let Some(x) = v.as_f64() {
                            new_target[i] = x;
                        }
                    }
                }
            }
        }
        self.last_target = Some(new_target);
        // Hold the control rate.
        let period = Duration::from_secs_f64(1.0 / self.params.control_hz);
        self.next_tick += period;
        let now = Instant::now();
        if self.next_tick > now {
            std::thread::sleep(self.next_tick - now);
        } else if now - self.next_tick > period {
            tracing::debug!("arx5: control loop behind by {:?}", now - self.next_tick);
            self.next_tick = now;
        }
        self.touch();
        let s = {
            let r = self.lock().state();
            r.map_err(|e| self.map_err(e))?
        };
        self.check_mode(&s)?;
        self.step += 1;
        let observation = self.observation(&s)?;
        Ok(StepOutcome {
            observation,
            reward: 0.0,
            done: self.step >= self.spec.max_steps,
            success: false,
            true_stage: None,
        })
    }

    fn frame(&mut self) -> Result<Option<RgbFrame>> {
        match &mut self.camera {
            Some(c) => Ok(Some(c.frame(self.step)?)),
            None => Ok(None),
        }
    }

    /// Damping: the arm stops following targets and is held by damping
    /// only. Errors when the sidecar cannot confirm it.
    fn safe_stop(&mut self) -> Result<()> {
        self.disarm();
        self.last_target = None;
        let r = self.lock().request("damping", Value::Null);
        match r {
            Ok(_) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }
}

impl Drop for Arx5Robot {
    fn drop(&mut self) {
        // Stop heartbeats first so the sidecar sees no more liveness.
        self.heartbeat = None;
        let r = self.lock().request("damping", Value::Null);
        if let Err(e) = r {
            tracing::warn!("arx5: damping on drop failed: {e}");
        }
        if let Some(mut p) = self.process.take() {
            p.shutdown(Duration::from_secs(5));
        }
    }
}

fn params_from(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Arx5Params> {
    let p: Arx5Params = ctx.parse(table)?;
    p.check().map_err(|(k, m)| ctx.config_error(&k, m))?;
    Ok(p)
}

fn validate(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    params_from(ctx, table).map(|_| ())
}

fn build(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Box<dyn RobotIo>> {
    let p = params_from(ctx, table)?;
    let base = ctx.resolve_path(".");
    Ok(Box::new(Arx5Robot::start(p, &base)?))
}

vadf_api::inventory::submit! {
    PluginEntry {
        name: "arx5",
        description: "ARX5 arm through the arx5-interface sidecar (hardware over CAN, or simulated), joint or Cartesian actions, V4L2/replay camera",
        validate,
        build: Constructor::RobotIo(build),
    }
}
