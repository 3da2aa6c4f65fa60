//! # vadf-gym
//!
//! The `gym` [`RobotIo`] plugin: any Python [gymnasium] environment, run in a
//! worker subprocess (`worker/vadf_gym_worker.py`) that speaks a small,
//! versioned JSON-lines protocol over stdin/stdout (see the script's header).
//!
//! - Start-up checks the protocol version and reports Python/gymnasium
//!   versions; a missing interpreter, an env that is not installed or a wrong
//!   env id is an error naming the cause (gymnasium's own message).
//! - Every answer is awaited with a timeout that covers the whole answer; an
//!   answer line longer than [`MAX_REPLY_BYTES`] is an error, not an
//!   unbounded read; a crashed or killed worker is an error carrying the
//!   tail of its stderr, never a hang.
//! - The worker never outlives us: it exits on stdin EOF (which a dead parent
//!   causes), [`GymRobot`]'s `Drop` closes and then kills it, and with
//!   `die_with_parent = true` it asks Linux to kill it when the spawning thread
//!   dies (`PR_SET_PDEATHSIG`; opt-in, since the kernel ties it to the thread,
//!   not the process, which would kill workers built on short-lived threads).
//!
//! [gymnasium]: https://gymnasium.farama.org
#![warn(missing_docs)]

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Deserialize;
use serde_json::{json, Value};
use vadf_api::lines::{read_line_limited, LineError};
use vadf_api::{BuildContext, Observation, RgbFrame, RobotIo, RobotSpec, StepOutcome};

pub mod protocol;
pub use protocol::WorkerInfo;

/// Protocol version this crate speaks; the worker reports its own in `hello`.
pub const PROTOCOL_VERSION: u64 = 1;

/// The longest answer line accepted: 16 MiB (a base64 RGB frame of about
/// 2300 × 2300 pixels).
pub const MAX_REPLY_BYTES: usize = 16 << 20;

/// The worker script shipped with this crate (used when the file at
/// [`DEFAULT_WORKER`] is gone, e.g. for an installed binary).
pub const WORKER_SOURCE: &str = include_str!("../worker/vadf_gym_worker.py");

/// Path of the worker script in the source tree.
pub const DEFAULT_WORKER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/worker/vadf_gym_worker.py");

/// Errors of the gym plugin.
#[derive(Debug, thiserror::Error)]
pub enum GymError {
    /// The worker process could not be started.
    #[error("cannot start the gym worker `{python}`: {message}")]
    Spawn {
        /// Interpreter asked for.
        python: String,
        /// Why, and what to do.
        message: String,
    },
    /// The worker answered with an error (env not installed, wrong id, bad action...).
    #[error("gym worker: `{cmd}` failed: {message}")]
    Remote {
        /// Request that failed.
        cmd: String,
        /// The Python exception, one line.
        message: String,
    },
    /// The worker died or closed its output.
    #[error("gym worker exited during `{cmd}` ({status}); its stderr ends with:\n{stderr}")]
    Exited {
        /// Request in flight.
        cmd: String,
        /// Exit status, if known.
        status: String,
        /// Last lines of its stderr.
        stderr: String,
    },
    /// No answer within the timeout.
    #[error("gym worker did not answer `{cmd}` within {secs} s (raise `timeout_s` if the env is slow); it was killed")]
    Timeout {
        /// Request in flight.
        cmd: String,
        /// Timeout used.
        secs: f64,
    },
    /// The worker's answer broke the protocol.
    #[error("gym worker protocol: {0}")]
    Protocol(String),
    /// An argument or an observation has the wrong size or value.
    #[error("{0}")]
    Invalid(String),
}

impl From<GymError> for vadf_api::VadfError {
    fn from(e: GymError) -> Self {
        vadf_api::VadfError::plugin("vadf-gym", e)
    }
}

type GResult<T> = std::result::Result<T, GymError>;

fn default_python() -> String {
    "python3".into()
}
fn default_success_key() -> Option<String> {
    Some("is_success".into())
}
fn default_timeout() -> f64 {
    30.0
}
fn default_startup_timeout() -> f64 {
    120.0
}

/// Config of the `gym` robot plugin.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GymParams {
    /// Python interpreter (default `python3` on PATH: the project venv's once `scripts/env.sh` is sourced).
    #[serde(default = "default_python")]
    pub python: String,
    /// Worker script; default: the one in this crate's source tree, else its embedded copy.
    #[serde(default)]
    pub worker: Option<PathBuf>,
    /// Gymnasium env id, e.g. `gym_pusht/PushT-v0`.
    pub env_id: String,
    /// Keyword arguments of `gymnasium.make` (a TOML table, sent as JSON).
    #[serde(default)]
    pub kwargs: toml::Table,
    /// Modules to import before `make` (default: the id's namespace, e.g. `gym_pusht`, when importable).
    #[serde(default)]
    pub imports: Option<Vec<String>>,
    /// Keys of a Dict observation to flatten and concatenate, in order (default: all, in the space's order).
    #[serde(default)]
    pub obs_keys: Option<Vec<String>>,
    /// Step limit of an episode (default: the env's `max_episode_steps`, else 1000).
    #[serde(default)]
    pub max_steps: Option<usize>,
    /// Control rate in Hz (default: the env's `render_fps` metadata, else 10).
    #[serde(default)]
    pub control_hz: Option<f64>,
    /// Render RGB frames (`render_mode = "rgb_array"`) into every observation's `image`.
    #[serde(default)]
    pub render: bool,
    /// Info key of the success flag (default `is_success`; gym-pusht and many envs set it).
    #[serde(default = "default_success_key")]
    pub success_key: Option<String>,
    /// Seconds to wait for an answer to reset/step/render.
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
    /// Seconds to wait for start-up (imports) and `make`.
    #[serde(default = "default_startup_timeout")]
    pub startup_timeout_s: f64,
    /// Robot name in the spec (default: the env id).
    #[serde(default)]
    pub name: Option<String>,
    /// Linux: the kernel kills the worker when the thread that built the robot exits
    /// (`PR_SET_PDEATHSIG`). Only for robots built and used on one long-lived thread.
    #[serde(default)]
    pub die_with_parent: bool,
}

impl GymParams {
    /// Params for `env_id` with every default.
    pub fn new(env_id: impl Into<String>) -> Self {
        GymParams {
            python: default_python(),
            worker: None,
            env_id: env_id.into(),
            kwargs: toml::Table::new(),
            imports: None,
            obs_keys: None,
            max_steps: None,
            control_hz: None,
            render: false,
            success_key: default_success_key(),
            timeout_s: default_timeout(),
            startup_timeout_s: default_startup_timeout(),
            name: None,
            die_with_parent: false,
        }
    }
}

/// The worker process and its pipes.
struct Worker {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<Result<Vec<u8>, LineError>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    dead: bool,
}

const STDERR_LINES: usize = 40;
const STDERR_LINE_BYTES: u64 = 64 << 10;

impl Worker {
    fn spawn(p: &GymParams) -> GResult<Worker> {
        let mut cmd = Command::new(&p.python);
        match &p.worker {
            Some(w) => {
                if !w.is_file() {
                    return Err(GymError::Spawn {
                        python: p.python.clone(),
                        message: format!("worker script {} does not exist", w.display()),
                    });
                }
                cmd.arg("-u").arg(w);
            }
            None if std::path::Path::new(DEFAULT_WORKER).is_file() => {
                cmd.arg("-u").arg(DEFAULT_WORKER);
            }
            None => {
                cmd.arg("-u").arg("-c").arg(WORKER_SOURCE);
            }
        }
        if p.die_with_parent {
            cmd.arg("--pdeathsig");
        }
        cmd.stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(|e| GymError::Spawn {
            python: p.python.clone(),
            message: if e.kind() == std::io::ErrorKind::NotFound {
                "not found; set `python` to an interpreter with gymnasium installed \
                 (source scripts/env.sh for the project venv)"
                    .into()
            } else {
                e.to_string()
            },
        })?;
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr_pipe = child.stderr.take().expect("piped stderr");
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name("vadf-gym-stdout".into())
            .spawn(move || {
                let mut r = BufReader::new(stdout);
                loop {
                    match read_line_limited(&mut r, MAX_REPLY_BYTES, None) {
                        Ok(None) => break,
                        Ok(Some(line)) => {
                            if tx.send(Ok(line)).is_err() {
                                break;
                            }
                        }
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            break;
                        }
                    }
                }
            })
            .map_err(|e| GymError::Spawn {
                python: p.python.clone(),
                message: e.to_string(),
            })?;
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        let sink = stderr.clone();
        std::thread::Builder::new()
            .name("vadf-gym-stderr".into())
            .spawn(move || {
                let mut r = BufReader::new(stderr_pipe);
                let mut buf = Vec::new();
                loop {
                    buf.clear();
                    // A line over the cap is kept in pieces, never unbounded.
                    match r
                        .by_ref()
                        .take(STDERR_LINE_BYTES)
                        .read_until(b'\n', &mut buf)
                    {
                        Ok(0) | Err(_) => break,
                        Ok(_) => {
                            let line = String::from_utf8_lossy(&buf).trim_end().to_string();
                            tracing::debug!(target: "vadf_gym::worker", "{line}");
                            let mut q = sink.lock().unwrap_or_else(|e| e.into_inner());
                            q.push_back(line);
                            while q.len() > STDERR_LINES {
                                q.pop_front();
                            }
                        }
                    }
                }
            })
            .map_err(|e| GymError::Spawn {
                python: p.python.clone(),
                message: e.to_string(),
            })?;
        Ok(Worker {
            child,
            stdin,
            lines: rx,
            stderr,
            dead: false,
        })
    }

    fn stderr_tail(&self) -> String {
        let q = self.stderr.lock().unwrap_or_else(|e| e.into_inner());
        if q.is_empty() {
            "(nothing)".into()
        } else {
            q.iter().cloned().collect::<Vec<_>>().join("\n")
        }
    }

    fn exited(&mut self, cmd: &str) -> GymError {
        self.dead = true;
        // Give the stderr thread a moment to collect the last lines.
        let status = match self.child.wait_timeout(Duration::from_millis(500)) {
            Some(s) => s,
            None => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                "killed".into()
            }
        };
        std::thread::sleep(Duration::from_millis(50));
        GymError::Exited {
            cmd: cmd.to_string(),
            status,
            stderr: self.stderr_tail(),
        }
    }

    fn request(&mut self, req: Value, timeout: Duration) -> GResult<Value> {
        let cmd = req["cmd"].as_str().unwrap_or("?").to_string();
        if self.dead {
            return Err(GymError::Exited {
                cmd,
                status: "exited earlier".into(),
                stderr: self.stderr_tail(),
            });
        }
        let line = serde_json::to_string(&req).map_err(|e| GymError::Protocol(e.to_string()))?;
        let write = self.stdin.as_mut().map(|s| {
            s.write_all(line.as_bytes())
                .and_then(|_| s.write_all(b"\n"))
                .and_then(|_| s.flush())
        });
        if !matches!(write, Some(Ok(()))) {
            return Err(self.exited(&cmd));
        }
        match self.lines.recv_timeout(timeout) {
            Ok(Ok(line)) => protocol::answer(&cmd, &line),
            Ok(Err(e @ LineError::TooLong { .. })) => {
                self.kill();
                Err(GymError::Protocol(format!(
                    "answer to `{cmd}`: {e} (for a rendered frame: lower the env's render size); the worker was killed"
                )))
            }
            Ok(Err(_)) | Err(RecvTimeoutError::Disconnected) => Err(self.exited(&cmd)),
            Err(RecvTimeoutError::Timeout) => {
                self.kill();
                Err(GymError::Timeout {
                    cmd,
                    secs: timeout.as_secs_f64(),
                })
            }
        }
    }

    fn kill(&mut self) {
        self.dead = true;
        self.stdin.take();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

trait WaitTimeout {
    fn wait_timeout(&mut self, d: Duration) -> Option<String>;
}

impl WaitTimeout for Child {
    fn wait_timeout(&mut self, d: Duration) -> Option<String> {
        let until = std::time::Instant::now() + d;
        loop {
            match self.try_wait() {
                Ok(Some(s)) => return Some(s.to_string()),
                Ok(None) if std::time::Instant::now() < until => {
                    std::thread::sleep(Duration::from_millis(10))
                }
                Ok(None) => return None,
                Err(e) => return Some(e.to_string()),
            }
        }
    }
}

/// A gymnasium env as a [`RobotIo`].
pub struct GymRobot {
    worker: Worker,
    info: WorkerInfo,
    spec: RobotSpec,
    params: GymParams,
    steps: usize,
}

fn toml_to_json(t: &toml::Table) -> Value {
    serde_json::to_value(t).unwrap_or(Value::Null)
}

impl GymRobot {
    /// Starts the worker, checks the protocol, makes the env.
    pub fn start(p: GymParams) -> GResult<GymRobot> {
        if !(p.timeout_s > 0.0 && p.startup_timeout_s > 0.0) {
            return Err(GymError::Invalid("timeouts must be positive".into()));
        }
        let mut worker = Worker::spawn(&p)?;
        let startup = Duration::from_secs_f64(p.startup_timeout_s);
        let info = match protocol::hello(worker.request(json!({"cmd": "hello"}), startup)?) {
            Ok(info) => info,
            Err(e) => {
                worker.kill();
                return Err(e);
            }
        };
        let make = worker.request(
            json!({
                "cmd": "make",
                "env_id": p.env_id,
                "kwargs": toml_to_json(&p.kwargs),
                "imports": p.imports,
                "obs_keys": p.obs_keys,
                "render": p.render,
            }),
            startup,
        )?;
        let mut spec = protocol::spec(&p, make)?;
        let mut robot = GymRobot {
            worker,
            info,
            spec: spec.clone(),
            params: p,
            steps: 0,
        };
        if robot.params.render {
            // Learn the frame size from one reset + render (every episode starts with reset anyway).
            robot.reset_inner(0)?;
            let f = robot.render_inner()?;
            spec.frame_size = Some([f.height, f.width]);
            robot.spec = spec;
        }
        Ok(robot)
    }

    /// What the worker reported at start-up.
    pub fn worker_info(&self) -> &WorkerInfo {
        &self.info
    }

    /// Process id of the worker.
    pub fn worker_pid(&self) -> u32 {
        self.worker.child.id()
    }

    fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.params.timeout_s)
    }

    fn reset_inner(&mut self, seed: u64) -> GResult<Observation> {
        let t = self.timeout();
        let v = self
            .worker
            .request(json!({"cmd": "reset", "seed": seed}), t)?;
        let obs = protocol::observation(&v, self.spec.state_dim)?;
        self.steps = 0;
        Ok(obs)
    }

    fn render_inner(&mut self) -> GResult<RgbFrame> {
        let t = self.timeout();
        let v = self.worker.request(json!({"cmd": "render"}), t)?;
        protocol::frame(&v)
    }
}

impl RobotIo for GymRobot {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> vadf_api::Result<Observation> {
        let mut obs = self.reset_inner(seed)?;
        if self.params.render {
            obs.image = Some(self.render_inner()?);
        }
        Ok(obs)
    }

    fn act(&mut self, action: &[f32]) -> vadf_api::Result<StepOutcome> {
        if action.len() != self.spec.action_dim {
            return Err(vadf_api::VadfError::shape(
                "action",
                format!("{} values ({})", self.spec.action_dim, self.spec.name),
                format!("{} values", action.len()),
            ));
        }
        if let Some((i, v)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(
                GymError::Invalid(format!("action[{i}] is {v}; actions must be finite")).into(),
            );
        }
        let t = self.timeout();
        let v = self
            .worker
            .request(json!({"cmd": "step", "action": action}), t)?;
        let mut observation = protocol::observation(&v, self.spec.state_dim)?;
        if self.params.render {
            observation.image = Some(self.render_inner()?);
        }
        self.steps += 1;
        let flags = protocol::step_flags(&v, self.params.success_key.as_deref());
        Ok(StepOutcome {
            observation,
            reward: flags.reward,
            done: flags.ended || flags.success || self.steps >= self.spec.max_steps,
            success: flags.success,
            true_stage: None,
        })
    }

    fn safe_stop(&mut self) -> vadf_api::Result<()> {
        // A simulator has nothing moving between steps; the worker stays up for the next reset.
        Ok(())
    }
}

impl Drop for GymRobot {
    fn drop(&mut self) {
        if !self.worker.dead {
            let _ = self
                .worker
                .request(json!({"cmd": "close"}), Duration::from_secs(2));
        }
        // Worker's own Drop reaps or kills the process.
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // EOF on stdin ends the worker's loop; kill it if it does not go.
        self.stdin.take();
        if self.child.wait_timeout(Duration::from_secs(2)).is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn parse(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<GymParams> {
    let p: GymParams = ctx.parse(table)?;
    if p.env_id.trim().is_empty() {
        return Err(ctx.config_error("env_id", "empty; e.g. \"gym_pusht/PushT-v0\""));
    }
    ctx.check_range("timeout_s", p.timeout_s, 0.001, 86_400.0)?;
    ctx.check_range("startup_timeout_s", p.startup_timeout_s, 0.001, 86_400.0)?;
    if let Some(hz) = p.control_hz {
        ctx.check_range("control_hz", hz, 1e-3, 1e4)?;
    }
    if p.max_steps == Some(0) {
        return Err(ctx.config_error("max_steps", "must be at least 1"));
    }
    if let Some(k) = &p.obs_keys {
        if k.is_empty() {
            return Err(ctx.config_error("obs_keys", "empty; leave it out to use every key"));
        }
    }
    Ok(p)
}

fn validate(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<()> {
    parse(ctx, table).map(|_| ())
}

fn build(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<Box<dyn RobotIo>> {
    let mut p = parse(ctx, table)?;
    if let Some(w) = &p.worker {
        p.worker = Some(ctx.resolve_path(w));
    }
    Ok(Box::new(GymRobot::start(p)?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "gym",
        description: "any Python gymnasium env (e.g. gym_pusht/PushT-v0) in a worker subprocess over JSON lines",
        validate,
        build: vadf_api::Constructor::RobotIo(build),
    }
}
