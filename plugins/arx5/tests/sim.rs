//! The ARX5 RobotIo against the sidecar's sim backend, through the real TCP
//! protocol. Every sidecar is started by the test and reaped on drop; each
//! test has its own CAN interface name (sidecars lock theirs).
mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use serde_json::{json, Value};
use vadf_api::RobotIo;
use vadf_arx5::protocol::{check_hello, Role, PROTOCOL_VERSION};
use vadf_arx5::Arx5Robot;

const HOME_TOL: f64 = 1e-6;

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

#[test]
fn reset_homes_and_a_joint_trajectory_reaches_its_target() {
    let mut r = start(
        "s01",
        "control_hz = 50.0\nsim_initial_joint_pos = [0.6, 0.8, 0.7, -0.4, 0.3, -0.5]",
    );
    assert_eq!(r.hello().robot_model, "X5");
    assert_eq!(r.hello().protocol, PROTOCOL_VERSION);
    assert!(
        r.hello().sdk.starts_with("arx5-interface "),
        "{}",
        r.hello().sdk
    );
    let spec = r.spec().clone();
    assert_eq!((spec.state_dim, spec.action_dim), (7, 7));
    // SDK limits (the X5 limits in arx5-interface; plugins/arx5/README.md).
    assert!((spec.action_high[0] - 2.618).abs() < 1e-6 && (spec.action_low[1] + 0.05).abs() < 1e-6);
    assert!((spec.action_high[6] - 0.088).abs() < 1e-6);

    let before = r.arm_state().unwrap();
    assert_eq!(before.mode, "damping");
    assert!((before.joint_pos[0] - 0.6).abs() < 1e-9);
    let obs = r.reset(0).unwrap();
    assert!(
        obs.state.iter().all(|x| (*x as f64).abs() < HOME_TOL),
        "{:?}",
        obs.state
    );
    assert_eq!(r.arm_state().unwrap().mode, "position");

    let goal = [0.4, 0.6, 0.5, -0.3, 0.2, 0.3, 0.04];
    let n = 25;
    let mut last = obs.state.clone();
    for k in 1..=n + 10 {
        let a = (k.min(n) as f64) / n as f64;
        let action: Vec<f32> = goal.iter().map(|g| (g * a) as f32).collect();
        let out = r.act(&action).unwrap();
        assert!(!out.done);
        // Tracking: never far behind the ramp (the SDK's 5 rad/s is ample).
        assert!(
            max_abs_diff(&f64s(&out.observation.state[..6]), &f64s(&action[..6])) < 0.05,
            "step {k}: {:?} vs {action:?}",
            out.observation.state
        );
        last = out.observation.state;
    }
    assert!(
        max_abs_diff(&f64s(&last[..6]), &goal[..6]) < 0.01,
        "{last:?}"
    );
    assert!((last[6] as f64 - goal[6]).abs() < 1e-3, "{last:?}");
    r.safe_stop().unwrap();
    assert_eq!(r.arm_state().unwrap().mode, "damping");
}

#[test]
fn a_cartesian_move_reaches_its_target() {
    let mut r = start("s02", "control_hz = 50.0\naction_mode = \"cartesian\"");
    let obs = r.reset(1).unwrap();
    let home = r.hello().home_pose.clone();
    assert!(
        max_abs_diff(&f64s(&obs.state[..6]), &home) < 1e-4,
        "{:?} vs {home:?}",
        obs.state
    );
    let mut goal = home.clone();
    goal[0] += 0.05;
    goal[1] += 0.03;
    goal[2] += 0.06;
    let n = 20;
    let mut last = obs.state.clone();
    for k in 1..=n + 10 {
        let a = (k.min(n) as f64) / n as f64;
        let mut action: Vec<f32> = home
            .iter()
            .zip(&goal)
            .map(|(h, g)| (h + (g - h) * a) as f32)
            .collect();
        action.push(0.02);
        last = r.act(&action).unwrap().observation.state;
    }
    let pos_err = max_abs_diff(&f64s(&last[..3]), &goal[..3]);
    let rot_err = max_abs_diff(&f64s(&last[3..6]), &goal[3..6]);
    assert!(
        pos_err < 0.005,
        "position error {pos_err} m: {last:?} vs {goal:?}"
    );
    assert!(
        rot_err < 0.02,
        "rotation error {rot_err} rad: {last:?} vs {goal:?}"
    );
    assert!((last[6] - 0.02).abs() < 1e-3);
}

#[test]
fn out_of_limit_and_jumping_commands_are_clipped() {
    let mut r = start(
        "s03",
        "control_hz = 50.0\nmax_joint_step = 0.2\nmax_gripper_step = 0.02",
    );
    r.reset(0).unwrap();
    let mut action = [10.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let out = r.act(&action).unwrap();
    let s = r.arm_state().unwrap();
    let t = s.target.clone().unwrap();
    assert!((t[0] - 0.2).abs() < 1e-9, "jump capped at 0.2 rad: {t:?}");
    assert!((s.gripper_pos - 0.02).abs() < 1e-3 || s.gripper_pos < 0.02 + 1e-9);
    assert!(out.observation.state[0] <= 0.2 + 1e-6);
    for _ in 0..40 {
        let st = r.act(&action).unwrap().observation.state;
        assert!(st[0] as f64 <= 2.618 + 1e-6, "beyond the SDK limit: {st:?}");
        assert!(
            st[6] as f64 <= 0.088 + 1e-6,
            "gripper beyond its width: {st:?}"
        );
    }
    let s = r.arm_state().unwrap();
    assert!((s.joint_pos[0] - 2.618).abs() < 1e-6, "{:?}", s.joint_pos);
    assert!((s.gripper_pos - 0.088).abs() < 1e-6, "{}", s.gripper_pos);
    // Below the lower limit of joint 2 (−0.05 rad).
    action = [2.618, -3.0, 0.0, 0.0, 0.0, 0.0, 0.088];
    for _ in 0..5 {
        r.act(&action).unwrap();
    }
    let s = r.arm_state().unwrap();
    assert!((s.joint_pos[1] + 0.05).abs() < 1e-6, "{:?}", s.joint_pos);
}

#[test]
fn nan_is_refused_and_nothing_is_sent() {
    let mut r = start("s04", "control_hz = 50.0");
    r.reset(0).unwrap();
    r.act(&[0.1, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0]).unwrap();
    let before = r.arm_state().unwrap().target.unwrap();
    let e = r
        .act(&[f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("action[0] is NaN") && e.contains("nothing was sent"),
        "{e}"
    );
    let e = r
        .act(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, f32::NEG_INFINITY])
        .unwrap_err()
        .to_string();
    assert!(e.contains("action[6] is -inf"), "{e}");
    let e = r.act(&[0.0; 3]).unwrap_err().to_string();
    assert!(e.contains("expected 7 values"), "{e}");
    assert_eq!(r.arm_state().unwrap().target.unwrap(), before);
    // Still in control after refusals.
    r.act(&[0.1, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0]).unwrap();
}

#[test]
fn the_sidecar_checks_and_clips_on_its_own() {
    let sc = sidecar("s05", &["--max-joint-step", "0.2"]);
    let mut c = Raw::new(&sc, "control");
    // Commands before reset: the arm starts in damping.
    let v = c.send(r#"{"op":"joint_cmd","pos":[0,0,0,0,0,0]}"#);
    assert_eq!(v["error"]["code"], "damping", "{v}");
    assert_eq!(c.send(r#"{"op":"reset_to_home"}"#)["mode"], "position");
    let v = c.send(r#"{"op":"joint_cmd","pos":[NaN,0,0,0,0,0]}"#);
    assert_eq!(v["error"]["code"], "not_finite", "{v}");
    assert!(
        v["error"]["message"].as_str().unwrap().contains("pos[0]"),
        "{v}"
    );
    let v = c.send(r#"{"op":"joint_cmd","pos":[0,0,1e999,0,0,0]}"#);
    assert_eq!(v["error"]["code"], "not_finite", "{v}");
    let v = c.send(r#"{"op":"joint_cmd","pos":[0,0,0,0,0]}"#);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("expected 6 numbers, found 5"),
        "{v}"
    );
    let v = c.send(r#"{"op":"gripper","pos":Infinity}"#);
    assert_eq!(v["error"]["code"], "not_finite", "{v}");
    let v = c.send(r#"{"op":"joint_cmd","pos":[10,-10,0.05,0,0,0],"gripper":-1}"#);
    assert_eq!(v["ok"], true, "{v}");
    let applied: Vec<f64> = serde_json::from_value(v["applied"].clone()).unwrap();
    assert!(
        max_abs_diff(&applied, &[0.2, -0.05, 0.05, 0.0, 0.0, 0.0]) < 1e-12,
        "{applied:?}"
    );
    let flags: Vec<String> = serde_json::from_value(v["clipped"].clone()).unwrap();
    for f in ["joint_limit", "joint_step", "gripper_limit"] {
        assert!(flags.iter().any(|x| x == f), "{f} missing from {flags:?}");
    }
    assert_eq!(v["gripper"], 0.0);
    // Observers may not command.
    let mut o = Raw::new(&sc, "observer");
    let v = o.send(r#"{"op":"joint_cmd","pos":[0,0,0,0,0,0]}"#);
    assert_eq!(v["error"]["code"], "not_controller", "{v}");
    // Only one controller.
    let mut second = Raw::bare(sc.addr());
    let v = second.send(&hello_line("control", sc.token()));
    assert_eq!(v["error"]["code"], "busy", "{v}");
}

#[test]
fn a_protocol_mismatch_names_both_versions() {
    let sc = sidecar("s06", &[]);
    let mut raw = Raw::bare(sc.addr());
    let v = raw.send(r#"{"op":"hello","protocol":99,"role":"control"}"#);
    let m = v["error"]["message"].as_str().unwrap();
    assert_eq!(v["error"]["code"], "protocol_mismatch");
    assert!(
        m.contains("client speaks 99") && m.contains(&format!("speaks {PROTOCOL_VERSION}")),
        "{m}"
    );
    // A mismatched hello closes the connection.
    assert!(raw.closed());
    // The client's own check, on a reply from a newer sidecar.
    let e = check_hello("127.0.0.1:1", json!({"protocol": 3, "sidecar": "9.9.9"}))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("speaks protocol 2") && e.contains("protocol 3 (sidecar 9.9.9)"),
        "{e}"
    );
}

#[test]
fn the_watchdog_damps_a_client_that_stops_sending() {
    let sc = sidecar("s07", &["--watchdog-ms", "100"]);
    let mut c = conn(&sc, Role::Control);
    let mut o = conn(&sc, Role::Observer);
    c.set_timeout(Duration::from_secs(20)).unwrap();
    c.request("reset_to_home", Value::Null).unwrap();
    c.request("joint_cmd", json!({"pos": [0.3, 0.2, 0.1, 0.0, 0.0, 0.0]}))
        .unwrap();
    // The controller goes silent; watch from a second connection.
    let t0 = Instant::now();
    let s = loop {
        let s = o.state().unwrap();
        if s.mode != "position" || t0.elapsed() > Duration::from_secs(10) {
            break s;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(s.mode, "damping", "{s:?}");
    assert!(s.reason.starts_with("watchdog"), "{}", s.reason);
    assert_eq!(s.watchdog_fired, 1);
    let silence = s.last_watchdog_silence_ms.unwrap();
    // Never early; late only by the watchdog's 5 ms polling plus scheduling
    // on a loaded machine (a loose bound, measured by the sidecar itself).
    assert!(
        (100.0..400.0).contains(&silence),
        "fired after {silence} ms"
    );
    // The arm no longer follows targets.
    let e = c
        .request("joint_cmd", json!({"pos": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("damping") && e.contains("watchdog"), "{e}");
    let s2 = o.state().unwrap();
    assert!(max_abs_diff(&s2.joint_pos, &s.joint_pos) < 1e-9);
    assert!(s2.joint_vel.iter().all(|v| *v == 0.0));
}

#[test]
fn the_heartbeat_holds_through_short_pauses_and_not_beyond() {
    let mut r = start(
        "s08",
        "control_hz = 50.0\nwatchdog_ms = 200\nhold_timeout_s = 1.0",
    );
    r.reset(0).unwrap();
    r.act(&[0.1, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0]).unwrap();
    // An inference pause of 2.5 watchdog periods: held by the heartbeat.
    std::thread::sleep(Duration::from_millis(500));
    r.act(&[0.15, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0]).unwrap();
    assert_eq!(r.arm_state().unwrap().watchdog_fired, 0);
    // A client stalled longer than hold_timeout_s: the watchdog damps the arm
    // and the next action is an error, not a silent re-enable.
    std::thread::sleep(Duration::from_millis(2000));
    let e = r
        .act(&[0.2, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("damping") && e.contains("watchdog"), "{e}");
    assert_eq!(r.arm_state().unwrap().watchdog_fired, 1);
    // reset re-enables explicitly.
    r.reset(0).unwrap();
    r.act(&[0.1, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0]).unwrap();
}

#[test]
fn dropping_the_client_damps_the_arm() {
    let sc = sidecar("s09", &[]);
    let mut o = conn(&sc, Role::Observer);
    {
        let mut r = start_connected(&sc, "control_hz = 50.0");
        assert_eq!(r.sidecar_pid(), None);
        r.reset(0).unwrap();
        r.act(&[0.2, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(o.state().unwrap().mode, "position");
    }
    let s = o.state().unwrap();
    assert_eq!(s.mode, "damping", "{s:?}");
    // The control slot is free again.
    let mut r = start_connected(&sc, "");
    r.reset(0).unwrap();
}

#[test]
fn a_killed_sidecar_is_a_clear_error_not_a_hang() {
    let mut sc = sidecar("s10", &[]);
    let mut r = start_connected(&sc, "control_hz = 50.0\nio_timeout_s = 1.0");
    r.reset(0).unwrap();
    for k in 0..5 {
        r.act(&[0.02 * k as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
    }
    sc.kill();
    let e = r
        .act(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("lost the sidecar"), "{e}");
    // Sticky: no silent reconnect or retry.
    let e = r.reset(1).unwrap_err().to_string();
    assert!(
        e.contains("lost the sidecar") && e.contains("already failed"),
        "{e}"
    );
    assert!(r.safe_stop().is_err());
}

#[test]
fn a_started_sidecar_exits_with_its_client() {
    let mut r = start("s11", "control_hz = 50.0");
    let pid = r.sidecar_pid().unwrap();
    r.reset(0).unwrap();
    drop(r);
    // /proc/<pid> disappears once the child is reaped.
    assert!(
        !Path::new(&format!("/proc/{pid}")).exists(),
        "sidecar {pid} still running"
    );
}

#[test]
fn sigterm_damps_the_arm_before_the_sidecar_exits() {
    let mut sc = sidecar("s12", &[]);
    let mut c = conn(&sc, Role::Control);
    c.set_timeout(Duration::from_secs(20)).unwrap();
    c.request("reset_to_home", Value::Null).unwrap();
    c.request("joint_cmd", json!({"pos": [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]}))
        .unwrap();
    let st = std::process::Command::new("kill")
        .args(["-TERM", &sc.pid().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let t0 = Instant::now();
    while sc.is_running() && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!sc.is_running(), "sidecar ignored SIGTERM");
    std::thread::sleep(Duration::from_millis(100));
    let out = sc.output_tail();
    assert!(out.contains("damping: signal SIGTERM"), "{out}");
    assert!(out.contains("VADF_ARX5_STOPPED mode=damping"), "{out}");
}

#[test]
fn an_emergency_is_an_error_and_never_retried() {
    let sc = sidecar("s13", &[]);
    let mut r = start_connected(&sc, "control_hz = 50.0");
    r.reset(0).unwrap();
    r.act(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    let mut o = conn(&sc, Role::Observer);
    o.request("sim_fault", Value::Null).unwrap();
    let e = r
        .act(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("emergency") && e.contains("not retried"), "{e}");
    let e = r.reset(0).unwrap_err().to_string();
    assert!(e.contains("emergency"), "{e}");
    let e = r
        .act(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("emergency"), "{e}");
    assert_eq!(o.state().unwrap().mode, "emergency");
}

#[test]
fn the_hardware_backend_without_a_can_bus_fails_clearly() {
    let e = match Arx5Robot::start(
        params(&format!("{}backend = \"hardware\"", on("can9"))),
        Path::new("."),
    ) {
        Ok(_) => panic!("a hardware sidecar started without a CAN bus"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("did not start") && e.contains("can9"), "{e}");
}

#[test]
fn act_before_reset_is_refused() {
    let mut r = start("s15", "");
    let e = r.act(&[0.0; 7]).unwrap_err().to_string();
    assert!(e.contains("call reset first"), "{e}");
}

#[test]
fn targets_stay_near_the_measured_position() {
    let sc = sidecar(
        "s16",
        &["--max-joint-step", "0.3", "--max-tracking-error", "0.1"],
    );
    let mut c = Raw::new(&sc, "control");
    assert_eq!(c.send(r#"{"op":"reset_to_home"}"#)["mode"], "position");
    // At home and at rest: a 0.3 rad step is cut to 0.1 rad from the measured pose.
    let v = c.send(r#"{"op":"joint_cmd","pos":[1,0,0,0,0,0]}"#);
    let applied: Vec<f64> = serde_json::from_value(v["applied"].clone()).unwrap();
    assert!((applied[0] - 0.1).abs() < 1e-9, "{v}");
    let flags: Vec<String> = serde_json::from_value(v["clipped"].clone()).unwrap();
    assert!(flags.contains(&"tracking_error".to_string()), "{flags:?}");
}

#[test]
fn damping_during_homing_wins() {
    // 2.5 rad from home at 5 rad/s: homing takes about 0.5 s.
    let sc = sidecar(
        "s17",
        &["--sim-initial-joint-pos", "2.5", "0", "0", "0", "0", "0"],
    );
    let mut c = Raw::new(&sc, "control");
    let mut o = Raw::new(&sc, "observer");
    let homing = std::thread::spawn(move || c.send(r#"{"op":"reset_to_home"}"#));
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(o.send(r#"{"op":"damping"}"#)["ok"], true);
    let v = homing.join().unwrap();
    assert_eq!(v["error"]["code"], "damping", "{v}");
    let s = o.send(r#"{"op":"get_state"}"#);
    assert_eq!(s["mode"], "damping", "{s}");
}
