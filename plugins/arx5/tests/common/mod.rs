//! Shared helpers of the sim tests: sidecars and robots on their own CAN
//! interface name (one per test) with this process's lock directory.
#![allow(dead_code)]
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;

use serde_json::Value;
use vadf_arx5::protocol::{Conn, Role, PROTOCOL_VERSION};
use vadf_arx5::sidecar::{default_python, SidecarProcess};
use vadf_arx5::{Arx5Params, Arx5Robot};

/// The lock (and token) directory of this test process.
pub fn lock_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("arx5-locks-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

/// TOML lines putting a robot on interface `can` with this process's locks.
pub fn on(can: &str) -> String {
    format!("can_interface = \"{can}\"\nlock_dir = {:?}\n", lock_dir())
}

pub fn params(toml: &str) -> Arx5Params {
    vadf_api::toml::from_str(toml).unwrap_or_else(|e| panic!("test config: {e}\n{toml}"))
}

/// A robot with a sidecar of its own on interface `can`.
pub fn start(can: &str, toml: &str) -> Arx5Robot {
    let t = format!("{}{toml}", on(can));
    Arx5Robot::start(params(&t), Path::new(".")).unwrap_or_else(|e| panic!("start: {e}"))
}

/// TOML lines connecting to the running sidecar `sc` (its token in a file).
pub fn connect_to(sc: &SidecarProcess) -> String {
    let f = lock_dir().join(format!("token-{}", sc.pid()));
    std::fs::write(&f, format!("{}\n", sc.token())).unwrap();
    format!("connect = \"{}\"\ntoken_file = {f:?}\n", sc.addr())
}

/// A robot connected to the running sidecar `sc`.
pub fn start_connected(sc: &SidecarProcess, toml: &str) -> Arx5Robot {
    let t = format!("{}{toml}", connect_to(sc));
    Arx5Robot::start(params(&t), Path::new(".")).unwrap_or_else(|e| panic!("start: {e}"))
}

/// Starts a sim sidecar on interface `can`; `Err` is its start-up failure.
pub fn try_sidecar(can: &str, args: &[&str]) -> Result<SidecarProcess, String> {
    let mut a: Vec<String> = ["--backend", "sim", "--can", can, "--lock-dir"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    a.push(lock_dir().display().to_string());
    a.extend(args.iter().map(|s| s.to_string()));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("sidecar/arx5_sidecar.py");
    SidecarProcess::spawn(
        &default_python(),
        Some(&script),
        &a,
        Duration::from_secs(60),
    )
    .map_err(|e| e.to_string())
}

/// A sim sidecar started by the test itself (so it can be killed or signalled).
pub fn sidecar(can: &str, args: &[&str]) -> SidecarProcess {
    try_sidecar(can, args).unwrap_or_else(|e| panic!("sidecar: {e}"))
}

pub fn conn(sc: &SidecarProcess, role: Role) -> Conn {
    let mut c = Conn::connect(sc.addr(), Duration::from_secs(5)).unwrap();
    c.hello(role, sc.token()).unwrap();
    c
}

pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// A raw line-protocol client, for what the Rust client never sends.
pub struct Raw {
    w: TcpStream,
    r: BufReader<TcpStream>,
}

impl Raw {
    /// Connected, before `hello`.
    pub fn bare(addr: &str) -> Raw {
        let w = TcpStream::connect(addr).unwrap();
        w.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let r = BufReader::new(w.try_clone().unwrap());
        Raw { w, r }
    }

    /// Connected and greeted with the sidecar's token in `role`.
    pub fn new(sc: &SidecarProcess, role: &str) -> Raw {
        let mut raw = Raw::bare(sc.addr());
        let h = raw.send(&hello_line(role, sc.token()));
        assert_eq!(h["ok"], true, "{h}");
        raw
    }

    pub fn send(&mut self, line: &str) -> Value {
        self.w.write_all(format!("{line}\n").as_bytes()).unwrap();
        let mut s = String::new();
        self.r.read_line(&mut s).unwrap();
        serde_json::from_str(&s).unwrap_or_else(|e| panic!("{e}: {s}"))
    }

    /// Whether the sidecar closed this connection (EOF within the read timeout).
    pub fn closed(&mut self) -> bool {
        let mut s = String::new();
        matches!(self.r.read_line(&mut s), Ok(0))
    }
}

/// A `hello` request line of this protocol version.
pub fn hello_line(role: &str, token: &str) -> String {
    format!(r#"{{"op":"hello","protocol":{PROTOCOL_VERSION},"role":"{role}","token":"{token}"}}"#)
}
