//! Starting and stopping the sidecar process.
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::Arx5Error;

/// The sidecar program, embedded so an installed binary can always start it.
pub const SIDECAR_SOURCE: &str = include_str!("../sidecar/arx5_sidecar.py");

/// The line prefix the sidecar prints once it listens.
pub const READY_PREFIX: &str = "VADF_ARX5_READY";

const TAIL_LINES: usize = 40;
/// A printed line longer than this is kept in pieces, never unbounded.
const LINE_BYTES: u64 = 64 << 10;

/// The Python interpreter to run the sidecar with when none is configured:
/// `$VADF_ARX5_PYTHON`, else `$VIRTUAL_ENV/bin/python3`, else `python3`.
pub fn default_python() -> PathBuf {
    if let Some(p) = std::env::var_os("VADF_ARX5_PYTHON") {
        return PathBuf::from(p);
    }
    if let Some(v) = std::env::var_os("VIRTUAL_ENV") {
        let p = Path::new(&v).join("bin").join("python3");
        if p.exists() {
            return p;
        }
    }
    PathBuf::from("python3")
}

/// A fresh session token: 32 random bytes from the thread's CSPRNG, as hex.
pub fn new_token() -> String {
    let bytes: [u8; 32] = rand::random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A running sidecar that this process started. Dropping it closes the
/// sidecar's stdin (it damps the arm and exits), waits briefly, then kills it.
pub struct SidecarProcess {
    child: Child,
    stdin: Option<ChildStdin>,
    token: String,
    addr: String,
    _script: Option<tempfile::TempPath>,
    tail: Arc<Mutex<VecDeque<String>>>,
}

fn push_tail(tail: &Mutex<VecDeque<String>>, line: String) {
    let mut t = tail.lock().unwrap_or_else(|p| p.into_inner());
    if t.len() == TAIL_LINES {
        t.pop_front();
    }
    t.push_back(line);
}

/// The embedded sidecar, written to a temporary file (removed on drop).
fn embedded_script() -> Result<tempfile::TempPath, Arx5Error> {
    let err = |source| Arx5Error::Spawn {
        command: "writing the embedded sidecar to a temporary file".into(),
        source,
    };
    let mut f = tempfile::Builder::new()
        .prefix("vadf-arx5-sidecar-")
        .suffix(".py")
        .tempfile()
        .map_err(err)?;
    f.write_all(SIDECAR_SOURCE.as_bytes()).map_err(err)?;
    Ok(f.into_temp_path())
}

/// The port of a `VADF_ARX5_READY port=N` line.
fn ready_port(line: &str) -> Option<u16> {
    let i = line.find(READY_PREFIX)?;
    line[i..]
        .split_whitespace()
        .find_map(|w| w.strip_prefix("port="))
        .and_then(|p| p.parse().ok())
}

/// Reads `pipe` line by line until it closes, in a thread: lines go to the
/// log and `tail`; with `ready`, the announced port goes there instead.
fn drain(
    pipe: impl std::io::Read + Send + 'static,
    tail: Arc<Mutex<VecDeque<String>>>,
    ready: Option<mpsc::Sender<u16>>,
) {
    std::thread::spawn(move || {
        let mut r = BufReader::new(pipe);
        let mut buf = Vec::new();
        loop {
            buf.clear();
            match r.by_ref().take(LINE_BYTES).read_until(b'\n', &mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
            let line = String::from_utf8_lossy(&buf).trim_end().to_string();
            match (&ready, ready_port(&line)) {
                (Some(tx), Some(port)) => {
                    let _ = tx.send(port);
                    continue;
                }
                (Some(_), None) => tracing::debug!(target: "vadf_arx5::sidecar", "{line}"),
                (None, _) => tracing::info!(target: "vadf_arx5::sidecar", "{line}"),
            }
            push_tail(&tail, line);
        }
    });
}

impl SidecarProcess {
    /// Starts `python script args... --exit-on-stdin-eof`, gives it a fresh
    /// session token on stdin (never argv or env, which other processes can
    /// read) and waits until it announces its port. `script = None` runs the
    /// embedded copy.
    pub fn spawn(
        python: &Path,
        script: Option<&Path>,
        args: &[String],
        startup_timeout: Duration,
    ) -> Result<SidecarProcess, Arx5Error> {
        let (script_path, temp) = match script {
            Some(p) => (p.to_path_buf(), None),
            None => {
                let tp = embedded_script()?;
                (tp.to_path_buf(), Some(tp))
            }
        };
        let command = format!(
            "{} {} {} --exit-on-stdin-eof",
            python.display(),
            script_path.display(),
            args.join(" ")
        );
        let mut child = Command::new(python)
            .arg("-u")
            .arg(&script_path)
            .args(args)
            .arg("--exit-on-stdin-eof")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| Arx5Error::Spawn {
                command: command.clone(),
                source: e,
            })?;
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let (tx, rx) = mpsc::channel::<u16>();
        // Both pipes are drained for the sidecar's whole life: a full pipe
        // would block the SDK's logging and with it the control loop.
        let stdout = child.stdout.take().expect("stdout is piped");
        drain(stdout, tail.clone(), Some(tx));
        let stderr = child.stderr.take().expect("stderr is piped");
        drain(stderr, tail.clone(), None);
        let token = new_token();
        let mut stdin = child.stdin.take();
        if let Some(s) = stdin.as_mut() {
            // A sidecar that already exited shows up below, with its output.
            let _ = s
                .write_all(format!("{token}\n").as_bytes())
                .and_then(|_| s.flush());
        }
        let mut proc = SidecarProcess {
            child,
            stdin,
            token,
            addr: String::new(),
            _script: temp,
            tail,
        };
        proc.wait_ready(&rx, &command, startup_timeout)?;
        Ok(proc)
    }

    /// Waits for the port the sidecar announces; an exit or a timeout is
    /// an error with the sidecar's last output.
    fn wait_ready(
        &mut self,
        rx: &mpsc::Receiver<u16>,
        command: &str,
        timeout: Duration,
    ) -> Result<(), Arx5Error> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(port) = rx.recv_timeout(Duration::from_millis(50)) {
                self.addr = format!("127.0.0.1:{port}");
                return Ok(());
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                // Let the drain threads catch the last lines.
                std::thread::sleep(Duration::from_millis(100));
                return Err(Arx5Error::StartFailed {
                    detail: format!("`{command}` exited with {status}"),
                    output: self.output_tail(),
                });
            }
            if Instant::now() > deadline {
                let out = self.output_tail();
                self.kill();
                return Err(Arx5Error::StartFailed {
                    detail: format!(
                        "`{command}` did not announce its port within {:.1} s",
                        timeout.as_secs_f64()
                    ),
                    output: out,
                });
            }
        }
    }

    /// `127.0.0.1:PORT` the sidecar listens on.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// The session token the sidecar requires in `hello`.
    pub fn token(&self) -> &str {
        &self.token
    }

    /// The sidecar's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The last lines the sidecar printed.
    pub fn output_tail(&self) -> String {
        let t = self.tail.lock().unwrap_or_else(|p| p.into_inner());
        t.iter().cloned().collect::<Vec<_>>().join("\n")
    }

    /// Whether the process is still running.
    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Kills the sidecar at once (SIGKILL: no damping; tests use it to
    /// simulate a crash) and reaps it.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Closes stdin (the sidecar damps the arm and exits), waits up to
    /// `grace`, then kills it. Idempotent.
    pub fn shutdown(&mut self, grace: Duration) {
        self.stdin = None;
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            match self.child.try_wait() {
                Ok(Some(_)) | Err(_) => return,
                Ok(None) => std::thread::sleep(Duration::from_millis(10)),
            }
        }
        tracing::warn!("the ARX5 sidecar did not exit within {grace:?}; killing it");
        self.kill();
    }
}

impl Drop for SidecarProcess {
    fn drop(&mut self) {
        // The hardware SDK holds damping for 2 s before releasing the motors.
        self.shutdown(Duration::from_secs(5));
    }
}
