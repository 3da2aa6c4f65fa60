//! The `arx5` robot's TOML table: its keys, defaults and checks.
use std::path::PathBuf;

use serde::Deserialize;
use serde_json::json;
use vadf_api::{BuildContext, Result};

use crate::protocol::ArmState;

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
    /// The sidecar's `--backend` name.
    pub(crate) fn as_str(self) -> &'static str {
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
    /// Number of state values this field gives for an arm of `dof` joints.
    pub(crate) fn len(self, dof: usize) -> usize {
        match self {
            StateField::JointPos | StateField::JointVel | StateField::JointTorque => dof,
            StateField::GripperPos | StateField::GripperVel => 1,
            StateField::EefPose => 6,
        }
    }

    /// Appends this field's values from `s` to `out`.
    pub(crate) fn extend(self, s: &ArmState, out: &mut Vec<f32>) {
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

/// Which camera feeds the observations' `image`.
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
    /// `[height, width]` every frame is resized to (bilinear), e.g. an
    /// image policy's `policy.image_size`, as DP's real-robot env resizes
    /// camera frames to its observation shape; none: the source's size.
    #[serde(default)]
    pub resize: Option<[u32; 2]>,
}

impl CameraParams {
    /// The keys of the other kind are refused; v4l2 needs its cargo feature.
    fn check(&self) -> std::result::Result<(), KeyError> {
        if let Some([h, w]) = self.resize {
            if !(8..=4096).contains(&h) || !(8..=4096).contains(&w) {
                return bad(
                    "camera.resize",
                    format!("[{h}, {w}]: [height, width] of 8 ..= 4096 pixels"),
                );
            }
        }
        match self.kind {
            CameraKind::Replay => {
                if self.path.is_none() {
                    return bad(
                        "camera.path",
                        "a replay camera needs `path` (a folder of PNG/JPEG frames or one image)",
                    );
                }
                if self.device.is_some()
                    || self.width.is_some()
                    || self.height.is_some()
                    || self.fps.is_some()
                    || self.fourcc.is_some()
                {
                    return bad(
                        "camera",
                        "device/width/height/fps/fourcc only apply to kind = \"v4l2\"",
                    );
                }
            }
            CameraKind::V4l2 => {
                if self.path.is_some() {
                    return bad(
                        "camera.path",
                        "only applies to kind = \"replay\"; use `device` for v4l2",
                    );
                }
                if let Some(f) = &self.fourcc {
                    if f != "YUYV" && f != "MJPG" {
                        return bad("camera.fourcc", format!("`{f}`; valid: YUYV, MJPG"));
                    }
                }
                if !cfg!(feature = "v4l2") {
                    return bad("camera.kind", "v4l2 cameras need vadf-arx5 built with the `v4l2` cargo feature (`cargo build --features vadf-arx5/v4l2`, needs libclang); use kind = \"replay\" otherwise");
                }
            }
        }
        Ok(())
    }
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
    /// With `connect`: the file whose first line is the running sidecar's
    /// session token (the line it was given on stdin at launch).
    #[serde(default)]
    pub token_file: Option<PathBuf>,
    /// With `connect`: allow a non-loopback address (the protocol is not
    /// encrypted; trusted networks only). Default false.
    #[serde(default)]
    pub allow_remote: bool,
    /// Where a started sidecar keeps its per-interface lock file (default
    /// `/tmp`): every sidecar of the machine must use the same one.
    #[serde(default)]
    pub lock_dir: Option<PathBuf>,
    /// A started sidecar also appends its log here (with wall-clock times):
    /// what it did after this client died.
    #[serde(default)]
    pub sidecar_log: Option<PathBuf>,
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
    /// Largest distance of a joint target from the measured position, rad:
    /// a blocked arm does not wind its target up (sidecar-side check).
    #[serde(default = "default_tracking")]
    pub max_tracking_error: f64,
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
    /// Camera source for the observations' `image`.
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
fn default_tracking() -> f64 {
    0.5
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

/// A config error: the key and what to change.
type KeyError = (String, String);

fn bad(k: &str, m: impl Into<String>) -> std::result::Result<(), KeyError> {
    Err((k.to_string(), m.into()))
}

impl Arx5Params {
    /// Range and consistency checks; `Err((key, message))`.
    pub fn check(&self) -> std::result::Result<(), KeyError> {
        self.check_ranges()?;
        self.check_layout()?;
        self.check_setup()?;
        match &self.camera {
            Some(c) => c.check(),
            None => Ok(()),
        }
    }

    /// Every numeric setting inside its valid range.
    fn check_ranges(&self) -> std::result::Result<(), KeyError> {
        let range = |k: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                bad(k, format!("{v} is out of range; valid: {lo} ..= {hi}"))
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
        range("max_tracking_error", self.max_tracking_error, 0.01, 3.0)?;
        range("io_timeout_s", self.io_timeout_s, 0.05, 60.0)?;
        range("reset_timeout_s", self.reset_timeout_s, 0.5, 120.0)?;
        range("startup_timeout_s", self.startup_timeout_s, 0.5, 300.0)?;
        if self.max_steps == 0 {
            return bad("max_steps", "must be at least 1");
        }
        Ok(())
    }

    /// The workspace box, the joint limits and the state layout.
    fn check_layout(&self) -> std::result::Result<(), KeyError> {
        finite_values("workspace_low", &self.workspace_low)?;
        finite_values("workspace_high", &self.workspace_high)?;
        ordered(
            ("workspace_low", &self.workspace_low),
            ("workspace_high", &self.workspace_high),
        )?;
        if let Some(v) = &self.joint_pos_min {
            finite_values("joint_pos_min", v)?;
        }
        if let Some(v) = &self.joint_pos_max {
            finite_values("joint_pos_max", v)?;
        }
        if let (Some(a), Some(b)) = (&self.joint_pos_min, &self.joint_pos_max) {
            if a.len() != b.len() {
                return bad(
                    "joint_pos_max",
                    format!("{} values but joint_pos_min has {}", b.len(), a.len()),
                );
            }
            ordered(("joint_pos_min", a), ("joint_pos_max", b))?;
        }
        if let Some(v) = &self.sim_initial_joint_pos {
            finite_values("sim_initial_joint_pos", v)?;
        }
        if let Some(s) = &self.state {
            if s.is_empty() {
                return bad("state", "list at least one field (joint_pos, joint_vel, joint_torque, gripper_pos, gripper_vel, eef_pose)");
            }
        }
        Ok(())
    }

    /// Settings that only fit together: the sim start pose, the interface, the address.
    fn check_setup(&self) -> std::result::Result<(), KeyError> {
        if self.sim_initial_joint_pos.is_some()
            && (self.backend != Backend::Sim || self.connect.is_some())
        {
            return bad(
                "sim_initial_joint_pos",
                "only applies to a sidecar this client starts with backend = \"sim\"",
            );
        }
        if !is_interface_name(&self.can_interface) {
            return bad(
                "can_interface",
                format!(
                    "`{}` is not an interface name (letters, digits, `_.-`, at most 15, as `ip link` shows)",
                    self.can_interface
                ),
            );
        }
        match &self.connect {
            Some(addr) => self.check_connect(addr),
            None => self.check_started(),
        }
    }

    /// `connect`: an `IP:PORT`, loopback unless `allow_remote`, with a token file.
    fn check_connect(&self, addr: &str) -> std::result::Result<(), KeyError> {
        let Ok(a) = addr.parse::<std::net::SocketAddr>() else {
            return bad(
                "connect",
                format!("`{addr}` is not `IP:PORT` (e.g. \"127.0.0.1:5555\")"),
            );
        };
        if !a.ip().is_loopback() && !self.allow_remote {
            return bad("connect", format!("`{addr}` is not a loopback address; the protocol is not encrypted: set `allow_remote = true` to connect anyway (trusted networks only)"));
        }
        if self.token_file.is_none() {
            return bad("token_file", "`connect` needs the running sidecar's session token: name the file whose first line was given to the sidecar on stdin");
        }
        if self.lock_dir.is_some() || self.sidecar_log.is_some() {
            return bad(
                "lock_dir",
                "`lock_dir` and `sidecar_log` apply to a sidecar this client starts, not with `connect`",
            );
        }
        Ok(())
    }

    /// A sidecar this client starts: it gets a fresh token and binds loopback.
    fn check_started(&self) -> std::result::Result<(), KeyError> {
        if self.token_file.is_some() {
            return bad(
                "token_file",
                "only applies with `connect`: a sidecar this client starts gets a fresh token",
            );
        }
        if self.allow_remote {
            return bad(
                "allow_remote",
                "only applies with `connect`: a sidecar this client starts listens on 127.0.0.1",
            );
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
            "--max-tracking-error".into(),
            self.max_tracking_error.to_string(),
            "--gain-scale".into(),
            self.gain_scale.to_string(),
            "--reset-timeout-s".into(),
            self.reset_timeout_s.to_string(),
        ];
        if let Some(q) = &self.sim_initial_joint_pos {
            a.push("--sim-initial-joint-pos".into());
            a.extend(q.iter().map(|x| x.to_string()));
        }
        for (flag, path) in [
            ("--lock-dir", &self.lock_dir),
            ("--log-file", &self.sidecar_log),
        ] {
            if let Some(p) = path {
                a.push(flag.into());
                a.push(p.display().to_string());
            }
        }
        a
    }
}

/// A Linux network interface name: 1 to 15 of `A-Z a-z 0-9 _ . -`.
pub(crate) fn is_interface_name(s: &str) -> bool {
    (1..=15).contains(&s.len())
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'-'))
}

/// Every value finite (TOML has `nan` and `inf`).
fn finite_values(key: &str, v: &[f64]) -> std::result::Result<(), KeyError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => bad(
            key,
            format!("{key}[{i}] is {}; limits must be finite", v[i]),
        ),
        None => Ok(()),
    }
}

/// Each lower bound strictly below its upper bound.
fn ordered(
    (lk, low): (&str, &[f64]),
    (hk, high): (&str, &[f64]),
) -> std::result::Result<(), KeyError> {
    match low.iter().zip(high).position(|(l, h)| l >= h) {
        Some(i) => bad(
            lk,
            format!(
                "{lk}[{i}] = {} must be below {hk}[{i}] = {}",
                low[i], high[i]
            ),
        ),
        None => Ok(()),
    }
}

/// Parses and checks the robot's table, errors naming the key.
pub(crate) fn params_from(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Arx5Params> {
    let p: Arx5Params = ctx.parse(table)?;
    p.check().map_err(|(k, m)| ctx.config_error(&k, m))?;
    Ok(p)
}
