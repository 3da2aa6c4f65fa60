//! Untrusted sidecar replies against fake sidecars (plain loopback TCP, no
//! Python): a reply line over the cap and a reply trickled byte by byte are
//! errors that break the connection, never an unbounded read or a read that
//! lasts as long as the peer likes; a `hello` or a state that does not fit
//! the arm is an error, never a panic.
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::time::Duration;

use serde_json::{json, Value};
use vadf_api::RobotIo;
use vadf_arx5::protocol::{Conn, MAX_REPLY_BYTES};
use vadf_arx5::{Arx5Error, Arx5Params, Arx5Robot};

/// A one-connection sidecar that answers the first request with `reply`.
fn fake_sidecar(reply: impl FnOnce(&mut TcpStream) + Send + 'static) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        let mut request = String::new();
        BufReader::new(s.try_clone().unwrap())
            .read_line(&mut request)
            .unwrap();
        reply(&mut s);
    });
    addr
}

fn lost_detail(e: Arx5Error) -> String {
    match e {
        Arx5Error::Lost { detail, .. } => detail,
        other => panic!("expected a lost connection, got {other}"),
    }
}

#[test]
fn a_reply_line_over_the_cap_is_an_error() {
    let addr = fake_sidecar(|s| {
        let pad = "x".repeat(MAX_REPLY_BYTES + 1);
        // The client stops reading at the cap and closes: a failed write is fine.
        let _ = writeln!(s, "{{\"id\":1,\"ok\":true,\"pad\":\"{pad}\"}}");
    });
    let mut c = Conn::connect(&addr, Duration::from_secs(30)).unwrap();
    let detail = lost_detail(c.request("get_state", serde_json::Value::Null).unwrap_err());
    assert!(
        detail.contains(&format!("longer than {MAX_REPLY_BYTES} bytes")),
        "{detail}"
    );
    // The stream is mid-line: the connection stays broken.
    let again = lost_detail(c.request("get_state", serde_json::Value::Null).unwrap_err());
    assert!(again.contains("already failed"), "{again}");
}

#[test]
fn a_trickled_reply_hits_the_deadline_of_the_whole_reply() {
    // One byte every 20 ms, each well inside the 300 ms timeout, for 6 s:
    // a timeout per read would wait for all of it and then succeed.
    let addr = fake_sidecar(|s| {
        let reply = format!("{{\"id\":1,\"ok\":true,\"pad\":\"{}\"}}\n", "x".repeat(300));
        for b in reply.as_bytes() {
            if s.write_all(&[*b]).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    });
    let mut c = Conn::connect(&addr, Duration::from_millis(300)).unwrap();
    let detail = lost_detail(c.request("get_state", serde_json::Value::Null).unwrap_err());
    assert!(detail.contains("did not finish within 0.3 s"), "{detail}");
}

/// A sidecar that answers every request with `answer(op)` (fields merged
/// into `{"id", "ok": true}`), until the client goes.
fn scripted_sidecar(answer: fn(&str) -> Value) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        let mut r = BufReader::new(s.try_clone().unwrap());
        let mut line = String::new();
        while r.read_line(&mut line).unwrap_or(0) > 0 {
            let req: Value = serde_json::from_str(&line).unwrap();
            let mut reply = answer(req["op"].as_str().unwrap());
            reply["id"] = req["id"].clone();
            reply["ok"] = json!(true);
            if writeln!(s, "{reply}").is_err() {
                return;
            }
            line.clear();
        }
    });
    addr
}

fn hello() -> Value {
    let six = |x: f64| json!([x, x, x, x, x, x]);
    json!({
        "protocol": 1, "sidecar": "fake", "sdk": "fake", "backend": "sim",
        "robot_model": "X5", "joint_dof": 6, "controller_dt": 0.002,
        "watchdog_ms": 100.0, "max_joint_step": 0.1, "max_gripper_step": 0.01,
        "max_eef_step_m": 0.01, "max_eef_step_rad": 0.05,
        "home_joint_pos": six(0.0), "home_pose": six(0.0), "role": "control",
        "limits": {
            "joint_pos_min": six(-3.0), "joint_pos_max": six(3.0),
            "joint_vel_max": six(1.0), "joint_torque_max": six(1.0),
            "ee_vel_max": six(1.0), "gripper_width": 0.08, "gripper_vel_max": 0.1
        }
    })
}

fn start(addr: &str, extra: &str) -> vadf_api::Result<Arx5Robot> {
    let p: Arx5Params =
        vadf_api::toml::from_str(&format!("connect = \"{addr}\"\n{extra}")).unwrap();
    Arx5Robot::start(p, std::path::Path::new("."))
}

#[test]
fn a_hello_with_a_negative_watchdog_is_an_error() {
    let addr = scripted_sidecar(|_| {
        let mut h = hello();
        h["watchdog_ms"] = json!(-1.0);
        h
    });
    // With the heartbeat on (the default), its period comes from the watchdog.
    let e = start(&addr, "").err().expect("refused").to_string();
    assert!(
        e.contains("watchdog_ms = -1") && e.contains("positive"),
        "{e}"
    );
}

#[test]
fn a_state_that_does_not_fit_the_arm_is_an_error() {
    let addr = scripted_sidecar(|op| match op {
        "hello" => hello(),
        // No joints at all: the arm has 6.
        _ => json!({
            "mode": "position", "reason": "", "joint_pos": [], "joint_vel": [],
            "joint_torque": [], "gripper_pos": 0.0, "gripper_vel": 0.0,
            "eef_pose": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "target": null,
            "last_cmd_age_ms": 0.0, "watchdog_fired": 0,
            "last_watchdog_silence_ms": null, "clip_count": 0
        }),
    });
    let mut robot = start(&addr, "hold_timeout_s = 0.0").unwrap();
    let e = robot.reset(0).err().expect("refused").to_string();
    assert!(
        e.contains("reset_to_home") && e.contains("joint_pos has 0 values, the arm has 6 joints"),
        "{e}"
    );
    // Acting on the unfit state (had reset taken it) must not panic either.
    assert!(robot.act(&[0.0; 7]).is_err());
}
