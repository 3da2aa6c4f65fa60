//! The `arx5` robot: starts or connects to the sidecar, applies the safety
//! limits and implements [`RobotIo`] over the protocol.
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use vadf_api::{
    BuildContext, Observation, Result, RobotIo, RobotSpec, StepOutcome, VadfError,
};

use crate::camera::{self, CameraSource};
use crate::error::Arx5Error;
use crate::heartbeat::Heartbeat;
use crate::params::{params_from, ActionMode, Arx5Params, CameraKind, CameraParams, StateField};
use crate::protocol::{self, ArmState, Conn, Hello, Role};
use crate::safety::{self, finite_action, Clipped, StepLimits};
use crate::sidecar::{self, SidecarProcess};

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
        let (process, addr) = start_sidecar(&params, &resolve)?;
        let mut conn = Conn::connect(&addr, io_timeout)?;
        let hello = conn.hello(Role::Control)?;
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

    /// The sidecar request for action `a` after the previous target `prev`:
    /// operation, fields, the clipped target and what was clipped.
    fn command(&self, a: Vec<f64>, prev: &[f64]) -> (&'static str, Value, Vec<f64>, Clipped) {
        let dof = self.hello.joint_dof;
        match self.params.action_mode {
            ActionMode::Joint => {
                let (t, c) = self.joint_limits.apply(&a, prev);
                let f = json!({"pos": &t[..dof], "gripper": t[dof]});
                ("joint_cmd", f, t, c)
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
                ("eef_cmd", f, t, c)
            }
        }
    }

    /// The target the sidecar applied, from its reply to a command for
    /// `target` (the previous target `prev` when no IK solution was found).
    fn applied_target(&self, reply: &Value, target: Vec<f64>, prev: Vec<f64>) -> Vec<f64> {
        let dof = self.hello.joint_dof;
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
        new_target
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

/// Connects to the configured running sidecar or starts one: the process
/// (None when connected) and its address.
fn start_sidecar(
    params: &Arx5Params,
    resolve: &dyn Fn(&Path) -> PathBuf,
) -> Result<(Option<SidecarProcess>, String)> {
    Ok(match &params.connect {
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
        let (op, fields, target, clipped) = self.command(a, &prev);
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
        self.last_target = Some(self.applied_target(&reply, target, prev));
        self.hold_rate();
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
