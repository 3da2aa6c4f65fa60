//! The `arx5` robot: starts or connects to the sidecar, applies the safety
//! limits and implements [`RobotIo`] over the protocol.
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use vadf_api::{BuildContext, Observation, Result, RobotIo, RobotSpec, StepOutcome, VadfError};

use crate::camera::{self, CameraSource};
use crate::error::Arx5Error;
use crate::error::{bad_reply, reply_error};
use crate::heartbeat::Heartbeat;
use crate::params::{params_from, ActionMode, Arx5Params, CameraKind, CameraParams, StateField};
use crate::protocol::{ArmState, Conn, Hello, Role};
use crate::safety::{self, finite_action, Clipped, StepLimits};
use crate::sidecar::{self, SidecarProcess};
use crate::validate::vector;

/// A fault that is never retried: every later call gives its error.
#[derive(Debug, Clone, PartialEq)]
enum Fault {
    /// The emergency state, with the sidecar's reason.
    Emergency(String),
    /// The sidecar's watchdog stopped checking.
    StaleWatchdog { age_ms: f64, limit_ms: f64 },
}

impl Fault {
    fn error(&self) -> Arx5Error {
        match self {
            Fault::Emergency(reason) => Arx5Error::Emergency {
                reason: reason.clone(),
            },
            &Fault::StaleWatchdog { age_ms, limit_ms } => {
                Arx5Error::WatchdogStale { age_ms, limit_ms }
            }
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
    fault: Option<Fault>,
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
        let (process, addr, token) = start_sidecar(&params, &resolve)?;
        let mut conn = Conn::connect(&addr, io_timeout)?;
        let hello = conn.hello(Role::Control, &token)?;
        let joint_limits = joint_limits(&params, &hello)?;
        let eef_limits = eef_limits(&params, &hello);
        let state_fields = params
            .state
            .clone()
            .unwrap_or_else(|| match params.action_mode {
                ActionMode::Joint => vec![StateField::JointPos, StateField::GripperPos],
                ActionMode::Cartesian => vec![StateField::EefPose, StateField::GripperPos],
            });
        let state_dim = state_fields.iter().map(|f| f.len(hello.joint_dof)).sum();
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
            // The sim backend stands in for the real arm (same sidecar, same
            // lock on `can_interface`): treated as hardware either way.
            physical: true,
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
                hello.watchdog_ms,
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
            fault: None,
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

    /// The arm follows commands and the sidecar's watchdog is alive; a stale
    /// watchdog damps the arm and is a sticky fault.
    fn check_state(&mut self, s: &ArmState) -> Result<()> {
        match s.mode.as_str() {
            "position" => {}
            "emergency" => return Err(self.set_fault(Fault::Emergency(s.reason.clone()))),
            _ => {
                self.disarm();
                return Err(Arx5Error::Damping {
                    reason: s.reason.clone(),
                }
                .into());
            }
        }
        let limit_ms = self.hello.watchdog_ms;
        if s.watchdog_age_ms <= limit_ms {
            return Ok(());
        }
        let fault = Fault::StaleWatchdog {
            age_ms: s.watchdog_age_ms,
            limit_ms,
        };
        let reason = format!("client: {}", fault.error());
        let r = self.lock().request("damping", json!({ "reason": reason }));
        if let Err(e) = r {
            tracing::warn!("arx5: damping after a stale watchdog failed: {e}");
        }
        Err(self.set_fault(fault))
    }

    /// Records a sticky fault (heartbeat stopped) and gives its error.
    fn set_fault(&mut self, f: Fault) -> VadfError {
        self.disarm();
        let e = f.error();
        self.fault = Some(f);
        e.into()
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
        let image = match &mut self.camera {
            Some(c) => Some(c.frame(self.step)?),
            None => None,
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
                return self.set_fault(Fault::Emergency(reason.clone()))
            }
            Arx5Error::Damping { .. } | Arx5Error::Lost { .. } => self.disarm(),
            _ => {}
        }
        e.into()
    }

    fn refuse_if_faulted(&self) -> Result<()> {
        match &self.fault {
            Some(f) => Err(f.error().into()),
            None => Ok(()),
        }
    }

    /// The sidecar request for action `a` after the previous target `prev`:
    /// operation, fields (the clipped target) and what was clipped.
    fn command(&self, a: Vec<f64>, prev: &[f64]) -> (&'static str, Value, Clipped) {
        let dof = self.hello.joint_dof;
        match self.params.action_mode {
            ActionMode::Joint => {
                let (t, c) = self.joint_limits.apply(&a, prev);
                let f = json!({"pos": &t[..dof], "gripper": t[dof]});
                ("joint_cmd", f, c)
            }
            ActionMode::Cartesian => {
                // Rotations are capped along the shortest way round.
                let mut a = a;
                for i in 3..6 {
                    a[i] = prev[i] + safety::wrap_angle(a[i] - prev[i]);
                }
                let (mut t, c) = self.eef_limits.apply(&a, prev);
                for x in &mut t[3..6] {
                    *x = safety::wrap_angle(*x);
                }
                let f = json!({"pose": &t[..6], "gripper": t[6]});
                ("eef_cmd", f, c)
            }
        }
    }

    /// The target the sidecar applied, from its reply to command `op` (the
    /// previous target `prev` when no IK solution was found). The sidecar's
    /// own clipping is authoritative; its reply is checked.
    fn applied_target(&self, op: &str, reply: &Value, prev: Vec<f64>) -> Result<Vec<f64>> {
        let dof = self.hello.joint_dof;
        let r: CommandReply = crate::protocol::parse(op, reply.clone())?;
        let (key, n, values) = match (self.params.action_mode, r.applied.is_some()) {
            (ActionMode::Joint, _) => ("applied", dof, r.applied),
            (ActionMode::Cartesian, true) => ("pose", 6, r.pose),
            (ActionMode::Cartesian, false) => {
                let ik = r.ik.as_deref().unwrap_or("?");
                tracing::warn!(
                    "arx5: no inverse-kinematics solution ({ik}); the arm holds its previous target"
                );
                return Ok(prev);
            }
        };
        let (Some(mut t), Some(g)) = (values, r.gripper) else {
            return Err(reply_error(op, format!("`{key}` or `gripper` is missing")).into());
        };
        bad_reply(
            op,
            vector(key, &t, n).and_then(|_| vector("gripper", &[g], 1)),
        )?;
        t.push(g);
        Ok(t)
    }

    /// Holds the control rate: sleeps until the next tick (a loop behind by
    /// more than a period starts over from now).
    fn hold_rate(&mut self) {
        let period = Duration::from_secs_f64(1.0 / self.params.control_hz);
        self.next_tick += period;
        let now = Instant::now();
        if self.next_tick > now {
            std::thread::sleep(self.next_tick - now);
        } else if now - self.next_tick > period {
            tracing::debug!("arx5: control loop behind by {:?}", now - self.next_tick);
            self.next_tick = now;
        }
    }
}

/// A command's reply: the target the sidecar applied.
#[derive(serde::Deserialize)]
struct CommandReply {
    /// Joint target applied (None: no IK solution, nothing applied).
    applied: Option<Vec<f64>>,
    /// Gripper target applied.
    gripper: Option<f64>,
    /// End-effector pose of the applied target (Cartesian commands).
    pose: Option<Vec<f64>>,
    /// The IK status name (Cartesian commands).
    ik: Option<String>,
}

/// The first line of `token_file`: a running sidecar's session token.
fn read_token(path: &Path) -> Result<String> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        VadfError::invalid(
            "arx5 `token_file`",
            format!("cannot read {}: {e}", path.display()),
        )
    })?;
    match text.lines().next().map(str::trim) {
        Some(t) if !t.is_empty() => Ok(t.to_string()),
        _ => Err(VadfError::invalid(
            "arx5 `token_file`",
            format!(
                "{} is empty; its first line must be the sidecar's token",
                path.display()
            ),
        )),
    }
}

/// Connects to the configured running sidecar or starts one: the process
/// (None when connected), its address and its session token.
fn start_sidecar(
    params: &Arx5Params,
    resolve: &dyn Fn(&Path) -> PathBuf,
) -> Result<(Option<SidecarProcess>, String, String)> {
    Ok(match &params.connect {
        Some(a) => {
            let file = params.token_file.as_deref().ok_or_else(|| {
                VadfError::invalid(
                    "arx5 `token_file`",
                    "`connect` needs the sidecar's token file",
                )
            })?;
            (None, a.clone(), read_token(&resolve(file))?)
        }
        None => {
            let python = params
                .python
                .clone()
                .unwrap_or_else(sidecar::default_python);
            let script = params.sidecar_script.as_deref().map(resolve);
            // The sidecar's own paths, relative to the config like the rest.
            let mut own = params.clone();
            for p in [&mut own.lock_dir, &mut own.sidecar_log] {
                *p = p.as_deref().map(resolve);
            }
            let p = SidecarProcess::spawn(
                &python,
                script.as_deref(),
                &own.sidecar_args(),
                Duration::from_secs_f64(params.startup_timeout_s),
            )?;
            let (a, t) = (p.addr().to_string(), p.token().to_string());
            (Some(p), a, t)
        }
    })
}

/// Joint-space limits: the SDK's joint and gripper limits, tightened by the
/// config's `joint_pos_min` / `joint_pos_max` (which may not widen them).
fn joint_limits(params: &Arx5Params, hello: &Hello) -> Result<StepLimits> {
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
            let bound = if is_min { &mut low } else { &mut high };
            tighten(key, u, sdk, is_min, hello, bound)?;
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
    Ok(StepLimits {
        low,
        high,
        max_step: step,
    })
}

/// Replaces `bound` by the user's limits `u` (config key `key`) after
/// checking they lie inside the SDK's `sdk` (a lower bound when `is_min`).
fn tighten(
    key: &str,
    u: &[f64],
    sdk: &[f64],
    is_min: bool,
    hello: &Hello,
    bound: &mut [f64],
) -> Result<()> {
    let dof = hello.joint_dof;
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
        bound[i] = u[i];
    }
    Ok(())
}

/// Cartesian limits: the configured workspace box, the gripper opening and
/// the per-action translation/rotation/gripper steps.
fn eef_limits(params: &Arx5Params, hello: &Hello) -> StepLimits {
    let mut el = params.workspace_low.to_vec();
    let mut eh = params.workspace_high.to_vec();
    el.push(0.0);
    eh.push(hello.limits.gripper_width);
    let mut es = vec![params.max_eef_step_m; 3];
    es.extend([params.max_eef_step_rad; 3]);
    es.push(params.max_gripper_step);
    StepLimits {
        low: el,
        high: eh,
        max_step: es,
    }
}

fn open_camera(
    c: &CameraParams,
    resolve: &dyn Fn(&Path) -> PathBuf,
) -> Result<Box<dyn CameraSource>> {
    let source = open_source(c, resolve)?;
    Ok(match c.resize {
        Some(size) => Box::new(camera::Resized::new(source, size)),
        None => source,
    })
}

fn open_source(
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
        self.refuse_if_faulted()?;
        self.disarm();
        // The sidecar gives up homing after reset_timeout_s (+1 s to reply).
        let io_timeout = Duration::from_secs_f64(self.params.io_timeout_s);
        let reset_timeout = Duration::from_secs_f64(self.params.reset_timeout_s + 1.0) + io_timeout;
        let r = {
            let mut c = self.lock();
            c.set_timeout(reset_timeout)
                .and_then(|_| c.request("reset_to_home", Value::Null))
                .and_then(|v| {
                    c.set_timeout(io_timeout)?;
                    c.parse_state("reset_to_home", v)
                })
        };
        let s = r.map_err(|e| self.map_err(e))?;
        self.check_state(&s)?;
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

    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        self.refuse_if_faulted()?;
        self.touch();
        let a = finite_action(action, self.spec.action_dim)?;
        let Some(prev) = self.last_target.clone() else {
            return Err(VadfError::invalid(
                "arx5 act",
                "the arm is not enabled: call reset first (it homes the arm and enables position control)",
            ));
        };
        let (op, fields, clipped) = self.command(a, &prev);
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
        self.last_target = Some(self.applied_target(op, &reply, prev)?);
        self.hold_rate();
        self.touch();
        let s = {
            let r = self.lock().state();
            r.map_err(|e| self.map_err(e))?
        };
        self.check_state(&s)?;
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
        let r = {
            let mut c = self.lock();
            let r = c.request("damping", Value::Null);
            c.close();
            r
        };
        if let Err(e) = r {
            tracing::warn!("arx5: damping on drop failed: {e}");
        }
        if let Some(mut p) = self.process.take() {
            p.shutdown(Duration::from_secs(5));
        }
    }
}

/// The registry's check of an `arx5` table.
pub(crate) fn validate(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    params_from(ctx, table).map(|_| ())
}

/// The registry's constructor of an `arx5` robot.
pub(crate) fn build(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Box<dyn RobotIo>> {
    let p = params_from(ctx, table)?;
    let base = ctx.resolve_path(".");
    Ok(Box::new(Arx5Robot::start(p, &base)?))
}
