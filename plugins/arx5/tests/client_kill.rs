//! A client process that dies (`kill -9`) or freezes (`kill -STOP`) in the
//! middle of an episode: its sidecar damps the arm within the watchdog
//! period, and a dead client's sidecar exits. The client is this test binary
//! run again with `CLIENT_ENV` set (its `client_process` test), so the test
//! can signal it; the sidecar's `--log-file` records what it did, with times.
mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use vadf_api::RobotIo;

const CLIENT_ENV: &str = "VADF_ARX5_TEST_CLIENT_DIR";
const WATCHDOG_MS: f64 = 200.0;

/// The client process of the tests below; does nothing unless they run it.
#[test]
#[ignore = "the client process of the kill tests, which run it themselves"]
fn client_process() {
    let Some(dir) = std::env::var_os(CLIENT_ENV).map(PathBuf::from) else {
        return;
    };
    let toml = format!(
        "can_interface = \"k-arm\"\nlock_dir = {dir:?}\nsidecar_log = {:?}\n\
         control_hz = 50.0\nwatchdog_ms = {WATCHDOG_MS}\nhold_timeout_s = 1.0",
        dir.join("sidecar.log")
    );
    let mut r = vadf_arx5::Arx5Robot::start(common::params(&toml), Path::new("."))
        .unwrap_or_else(|e| panic!("start: {e}"));
    r.reset(0).unwrap();
    println!("CLIENT sidecar_pid={}", r.sidecar_pid().unwrap());
    let t0 = Instant::now();
    for k in 0.. {
        let q = 0.2 * (k as f32 * 0.05).sin();
        if let Err(e) = r.act(&[q, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0]) {
            println!("CLIENT error: {e}");
            return;
        }
        if k == 10 {
            println!("CLIENT acting");
        }
        // Never outlive a test that lost track of it.
        assert!(t0.elapsed() < Duration::from_secs(60), "client timeout");
    }
}

/// The client process, its stdout lines, and its folder (locks, sidecar log).
struct Client {
    child: Child,
    lines: mpsc::Receiver<String>,
    dir: tempfile::TempDir,
}

impl Client {
    fn spawn() -> Client {
        let dir = tempfile::tempdir().unwrap();
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["client_process", "--exact", "--ignored", "--nocapture"])
            .env(CLIENT_ENV, dir.path())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let out = BufReader::new(child.stdout.take().unwrap());
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for l in out.lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        Client { child, lines, dir }
    }

    /// The rest of the first line starting with `prefix` (30 s at most).
    fn expect(&self, prefix: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(30);
        while let Some(left) = deadline.checked_duration_since(Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    if let Some(rest) = l.strip_prefix(prefix) {
                        return rest.to_string();
                    }
                }
                Err(_) => break,
            }
        }
        panic!("the client never printed `{prefix}`");
    }

    fn signal(&self, sig: &str) {
        let st = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(st.success(), "kill {sig}");
    }

    /// The first sidecar log line containing `what` logged after `since`,
    /// and its delay after `since`, s (waits up to 5 s).
    fn logged_after(&self, since: f64, what: &str) -> (f64, String) {
        let t0 = Instant::now();
        loop {
            let log =
                std::fs::read_to_string(self.dir.path().join("sidecar.log")).unwrap_or_default();
            let hit = log.lines().find_map(|l| {
                let t: f64 = l
                    .strip_prefix("t=")?
                    .split_whitespace()
                    .next()?
                    .parse()
                    .ok()?;
                (t >= since && l.contains(what)).then(|| (t - since, l.to_string()))
            });
            if let Some(h) = hit {
                return h;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "no `{what}` logged:\n{log}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// Whether process `pid` has exited (gone, or a zombie nobody reaped yet).
fn exited(pid: &str) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z'),
    }
}

fn wait_exited(pid: &str) -> bool {
    let t0 = Instant::now();
    while !exited(pid) {
        if t0.elapsed() > Duration::from_secs(10) {
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    true
}

#[test]
fn a_killed_client_leaves_the_arm_damped_and_no_sidecar_behind() {
    let mut c = Client::spawn();
    let pid = c.expect("CLIENT sidecar_pid=");
    c.expect("CLIENT acting");
    let killed_at = now();
    c.signal("-KILL");
    let _ = c.child.wait();
    let (delay, line) = c.logged_after(killed_at, "damping: ");
    assert!(
        line.contains("stdin closed") || line.contains("control connection closed"),
        "{line}"
    );
    assert!(
        delay < WATCHDOG_MS / 1000.0,
        "damped {delay} s after the kill: {line}"
    );
    assert!(
        wait_exited(&pid),
        "sidecar {pid} outlived its killed client"
    );
    let (_, line) = c.logged_after(killed_at, "stopped: ");
    assert!(line.contains("final mode damping"), "{line}");
}

#[test]
fn a_frozen_client_is_damped_by_the_watchdog() {
    let mut c = Client::spawn();
    let pid = c.expect("CLIENT sidecar_pid=");
    c.expect("CLIENT acting");
    let stopped_at = now();
    c.signal("-STOP");
    let (delay, line) = c.logged_after(stopped_at, "damping: watchdog");
    // The last command came at most one control period before the stop.
    assert!(
        delay < (WATCHDOG_MS + 300.0) / 1000.0,
        "damped {delay} s after the stop: {line}"
    );
    assert!(
        !exited(&pid),
        "the sidecar of a frozen client keeps running (damped)"
    );
    c.signal("-CONT");
    // Thawed, the client is told, and does not silently move again.
    let e = c.expect("CLIENT error: ");
    assert!(e.contains("damping") && e.contains("watchdog"), "{e}");
    assert!(c.child.wait().unwrap().success());
    assert!(wait_exited(&pid), "sidecar {pid} outlived its client");
}
