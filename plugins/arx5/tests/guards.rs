//! What keeps a second controller, a stranger, a dead watchdog or a stuck
//! homing from moving the arm: the interface lock, the session token, the
//! loopback rule, the watchdog's heartbeat and the homing deadline (sim backend).
mod common;

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use serde_json::Value;
use vadf_api::RobotIo;
use vadf_arx5::protocol::{check_hello, ArmState, Conn, Role, PROTOCOL_VERSION};
use vadf_arx5::Arx5Robot;

fn start_err(toml: &str) -> String {
    match Arx5Robot::start(params(toml), Path::new(".")) {
        Ok(_) => panic!("started: {toml}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_second_sidecar_on_one_interface_is_refused_naming_the_holder() {
    let mut first = sidecar("g-excl", &[]);
    let e = try_sidecar("g-excl", &[])
        .err()
        .expect("a second sidecar started");
    let holder = format!("pid {}", first.pid());
    assert!(
        e.contains("`g-excl` is already in use") && e.contains(&holder),
        "{e}"
    );
    // A client starting its own sidecar there is refused the same way.
    let e = start_err(&on("g-excl"));
    assert!(e.contains("already in use") && e.contains(&holder), "{e}");
    // Another interface is free.
    drop(sidecar("g-excl2", &[]));
    // The kernel drops the lock of a killed sidecar: no stale lock.
    first.kill();
    let again = sidecar("g-excl", &[]);
    let mut o = conn(&again, Role::Observer);
    assert_eq!(o.state().unwrap().mode, "damping");
}

#[test]
fn two_robots_on_one_interface_the_second_is_refused() {
    let r = start("g-two", "");
    let pid = r.sidecar_pid().unwrap();
    let e = start_err(&on("g-two"));
    assert!(
        e.contains("did not start") && e.contains(&format!("pid {pid}")),
        "{e}"
    );
    drop(r);
    // Released with the first robot.
    start("g-two", "");
}

#[test]
fn a_bad_or_missing_token_is_refused_and_the_connection_closed() {
    let sc = sidecar("g-token", &[]);
    let wrong = "0".repeat(64);
    for line in [
        hello_line("control", &wrong),
        hello_line("observer", &wrong),
        format!(r#"{{"op":"hello","protocol":{PROTOCOL_VERSION},"role":"observer"}}"#),
    ] {
        let mut raw = Raw::bare(sc.addr());
        let v = raw.send(&line);
        assert_eq!(v["error"]["code"], "unauthorized", "{line} => {v}");
        assert!(raw.closed(), "{line}: connection left open");
    }
    let mut c = Conn::connect(sc.addr(), Duration::from_secs(5)).unwrap();
    let e = c.hello(Role::Control, &wrong).unwrap_err().to_string();
    assert!(e.contains("unauthorized") && e.contains("token"), "{e}");
    // A client with the wrong token file cannot take control...
    let f = lock_dir().join("wrong-token");
    std::fs::write(&f, &wrong).unwrap();
    let t = format!("connect = \"{}\"\ntoken_file = {f:?}", sc.addr());
    let e = start_err(&t);
    assert!(e.contains("unauthorized"), "{e}");
    // ... and the right one can: the failed attempts did not take the role.
    let mut r = start_connected(&sc, "");
    r.reset(0).unwrap();
}

#[test]
fn a_sidecar_without_a_token_on_stdin_does_not_start() {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("sidecar/arx5_sidecar.py");
    let dir = lock_dir().display().to_string();
    let mut child = Command::new(vadf_arx5::sidecar::default_python())
        .arg(&script)
        .args(["--backend", "sim", "--can", "g-notok", "--lock-dir", &dir])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(b"short\n").unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("session token") && err.contains("stdin"),
        "{err}"
    );
}

#[test]
fn only_the_controller_may_stop_the_sidecar() {
    let mut sc = sidecar("g-stop", &[]);
    let mut o = Raw::new(&sc, "observer");
    let v = o.send(r#"{"op":"stop"}"#);
    assert_eq!(v["error"]["code"], "not_controller", "{v}");
    assert!(sc.is_running());
    let mut c = Raw::new(&sc, "control");
    assert_eq!(c.send(r#"{"op":"stop"}"#)["ok"], true);
    let t0 = Instant::now();
    while sc.is_running() && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!sc.is_running(), "stop did not stop the sidecar");
}

#[test]
fn a_non_loopback_listen_address_needs_allow_remote() {
    let e = try_sidecar("g-remote", &["--host", "0.0.0.0"])
        .err()
        .expect("listened on 0.0.0.0");
    assert!(
        e.contains("not a loopback address") && e.contains("--allow-remote"),
        "{e}"
    );
    let sc = sidecar("g-remote", &["--host", "0.0.0.0", "--allow-remote"]);
    assert_eq!(conn(&sc, Role::Observer).state().unwrap().mode, "damping");
}

/// Polls `o` until `done` holds (10 s at most); the last state.
fn wait_for(o: &mut Conn, done: impl Fn(&ArmState) -> bool) -> ArmState {
    let t0 = Instant::now();
    loop {
        let s = o.state().unwrap();
        if done(&s) || t0.elapsed() > Duration::from_secs(10) {
            return s;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn a_failing_watchdog_damps_and_enters_the_emergency_state() {
    let sc = sidecar("g-wdraise", &[]);
    let mut r = start_connected(&sc, "control_hz = 50.0");
    r.reset(0).unwrap();
    r.act(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    let mut o = conn(&sc, Role::Observer);
    o.request("sim_fault", serde_json::json!({"what": "watchdog_raise"}))
        .unwrap();
    let s = wait_for(&mut o, |s| s.mode != "position");
    assert_eq!(s.mode, "emergency", "{s:?}");
    assert!(s.reason.contains("watchdog failed"), "{}", s.reason);
    assert!(s.target.is_none() && s.joint_vel.iter().all(|v| *v == 0.0));
    let e = r
        .act(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("emergency") && e.contains("watchdog failed"),
        "{e}"
    );
    assert!(r.reset(0).unwrap_err().to_string().contains("not retried"));
}

#[test]
fn a_stalled_watchdog_is_caught_by_the_client_which_damps_the_arm() {
    let sc = sidecar("g-wdhang", &[]);
    let mut r = start_connected(&sc, "control_hz = 50.0\nwatchdog_ms = 200");
    r.reset(0).unwrap();
    let mut o = conn(&sc, Role::Observer);
    o.request("sim_fault", serde_json::json!({"what": "watchdog_hang"}))
        .unwrap();
    let t0 = Instant::now();
    let e = loop {
        match r.act(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]) {
            Err(e) => break e.to_string(),
            Ok(_) => assert!(t0.elapsed() < Duration::from_secs(5), "never noticed"),
        }
    };
    assert!(
        e.contains("watchdog has not checked the arm") || e.contains("watchdog heartbeat is stale"),
        "{e}"
    );
    let s = o.state().unwrap();
    assert_eq!(s.mode, "damping", "{s:?}");
    assert!(
        s.reason.starts_with("damping requested: client"),
        "{}",
        s.reason
    );
    assert!(s.watchdog_age_ms > 200.0, "{s:?}");
    // Sticky: re-homing does not hide a dead watchdog.
    let e = r.reset(0).unwrap_err().to_string();
    assert!(e.contains("watchdog"), "{e}");
}

#[test]
fn homing_runs_under_a_deadline_the_watchdog_enforces() {
    let sc = sidecar(
        "g-homing",
        &[
            "--reset-timeout-s",
            "1.0",
            "--sim-initial-joint-pos",
            "1",
            "0",
            "0",
            "0",
            "0",
            "0",
        ],
    );
    let mut o = Raw::new(&sc, "observer");
    assert_eq!(
        o.send(r#"{"op":"sim_fault","what":"homing_hang"}"#)["ok"],
        true
    );
    let mut c = Raw::new(&sc, "control");
    let t0 = Instant::now();
    let homing = std::thread::spawn(move || {
        let v = c.send(r#"{"op":"reset_to_home"}"#);
        (v, t0.elapsed(), c)
    });
    // The watchdog damps at the deadline, before the reply gives up waiting.
    let damped_at = loop {
        let s = o.send(r#"{"op":"get_state"}"#);
        if s["reason"].as_str().unwrap_or("").contains("deadline") || t0.elapsed().as_secs() > 10 {
            break t0.elapsed();
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let (v, replied_at, mut c) = homing.join().unwrap();
    assert_eq!(v["error"]["code"], "damping", "{v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("deadline of 1"),
        "{v}"
    );
    assert!(
        damped_at >= Duration::from_secs(1) && damped_at < replied_at,
        "{damped_at:?} {replied_at:?}"
    );
    assert!(replied_at < Duration::from_secs(4), "{replied_at:?}");
    let s = o.send(r#"{"op":"get_state"}"#);
    assert_eq!(s["mode"], "damping", "{s}");
    // The hung homing still holds the SDK: no second one on top of it.
    let v = c.send(r#"{"op":"reset_to_home"}"#);
    assert_eq!(v["error"]["code"], "busy", "{v}");
}

#[test]
fn every_hello_and_state_field_is_checked() {
    let sc = sidecar("g-fields", &[]);
    let mut raw = Raw::bare(sc.addr());
    let hello = raw.send(&hello_line("observer", sc.token()));
    check_hello("test", hello.clone()).unwrap();
    let spoil = |path: &str, v: Value| {
        let mut h = hello.clone();
        *h.pointer_mut(path).unwrap() = v;
        check_hello("test", h).unwrap_err().to_string()
    };
    let e = spoil("/watchdog_ms", (-5.0).into());
    assert!(e.contains("`watchdog_ms` = -5 must be positive"), "{e}");
    let e = spoil("/home_pose", serde_json::json!([0.0, 0.1]));
    assert!(e.contains("`home_pose`: expected 6 values, found 2"), "{e}");
    let e = spoil("/limits/joint_pos_max", serde_json::json!([1.0]));
    assert!(
        e.contains("`limits.joint_pos_max`: expected 6 values, found 1"),
        "{e}"
    );
    let e = spoil("/controller_dt", Value::Null);
    assert!(e.contains("bad reply") && e.contains("hello"), "{e}");
    let state = raw.send(r#"{"op":"get_state"}"#);
    let s: ArmState = serde_json::from_value(state).unwrap();
    s.check(6).unwrap();
    let mut short = s.clone();
    short.joint_pos.pop();
    let e = short.check(6).unwrap_err();
    assert!(e.contains("`joint_pos`: expected 6 values, found 5"), "{e}");
    let mut nan = s;
    nan.eef_pose[4] = f64::NAN;
    assert!(nan.check(6).unwrap_err().contains("`eef_pose[4]` is NaN"));
}
