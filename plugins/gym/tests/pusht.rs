//! The `gym` robot driving gym-pusht (PyPI) in a worker, compared with
//! gym-pusht called directly from Python; start-up and crash failures.
use std::process::Command;

use vadf_api::testing::fixtures;
use vadf_api::RobotIo;
use vadf_gym::{GymError, GymParams, GymRobot};

fn python() -> String {
    std::env::var("VADF_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(x) = src {
        s.push_str(": ");
        s.push_str(&x.to_string());
        src = x.source();
    }
    s
}

fn pusht(obs_type: &str) -> GymParams {
    let mut p = GymParams::new("gym_pusht/PushT-v0");
    p.python = python();
    p.kwargs.insert("obs_type".into(), obs_type.into());
    p
}

const ACTIONS: [[f32; 2]; 5] = [
    [300.0, 300.0],
    [310.5, 280.0],
    [250.0, 260.0],
    [200.0, 200.0],
    [180.25, 190.75],
];

/// Reset with a seed and a few steps, in plain Python, as JSON.
fn reference(seed: u64) -> serde_json::Value {
    let script = r#"
import json, sys
import numpy as np
import gymnasium as gym
import gym_pusht  # registers gym_pusht/PushT-v0
env = gym.make("gym_pusht/PushT-v0", obs_type="environment_state_agent_pos")
flat = lambda o: np.concatenate([o["environment_state"], o["agent_pos"]]).tolist()
obs, _ = env.reset(seed=int(sys.argv[1]))
out = {"reset": flat(obs), "steps": []}
for a in json.loads(sys.argv[2]):
    o, r, te, tr, info = env.step(np.array(a, dtype=np.float32))
    out["steps"].append({"obs": flat(o), "reward": float(r), "terminated": bool(te)})
print(json.dumps(out))
"#;
    let actions = serde_json::to_string(&ACTIONS).unwrap();
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .arg(seed.to_string())
        .arg(actions)
        .output()
        .expect("python3 on PATH (source scripts/env.sh for the venv with gym-pusht)");
    assert!(
        out.status.success(),
        "reference python failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn assert_close(got: &[f32], want: &serde_json::Value, what: &str) {
    let want: Vec<f64> = want
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            (*g as f64 - w).abs() <= 1e-4 * w.abs().max(1.0),
            "{what}[{i}]: rust {g} vs python {w}"
        );
    }
}

#[test]
fn pusht_matches_python_reset_and_steps() {
    let mut p = pusht("environment_state_agent_pos");
    p.obs_keys = Some(vec!["environment_state".into(), "agent_pos".into()]);
    let mut robot = GymRobot::start(p).unwrap();
    let info = robot.worker_info().clone();
    assert_eq!(info.protocol, vadf_gym::PROTOCOL_VERSION);
    assert!(info.gymnasium.starts_with('1'), "{info:?}");
    let spec = robot.spec().clone();
    assert_eq!(spec.state_dim, 18, "16 keypoint coordinates + agent_pos");
    assert_eq!(spec.action_dim, 2);
    assert_eq!(
        (spec.action_low.clone(), spec.action_high.clone()),
        (vec![0.0; 2], vec![512.0; 2])
    );
    assert_eq!(
        spec.max_steps, 300,
        "gym-pusht registers max_episode_steps=300"
    );
    assert_eq!(spec.control_hz, 10.0, "render_fps metadata");

    let want = reference(42);
    let obs = robot.reset(42).unwrap();
    assert_close(&obs.state, &want["reset"], "reset obs");
    assert!(obs.image.is_none(), "render is off");
    for (k, a) in ACTIONS.iter().enumerate() {
        let out = robot.act(a).unwrap();
        let w = &want["steps"][k];
        assert_close(&out.observation.state, &w["obs"], &format!("step {k} obs"));
        assert!((out.reward as f64 - w["reward"].as_f64().unwrap()).abs() < 1e-5);
        assert_eq!(out.done, w["terminated"].as_bool().unwrap());
    }
    // Same seed, same start; another seed, another start.
    let again = robot.reset(42).unwrap();
    assert_eq!(again.state, obs.state);
    let other = robot.reset(7).unwrap();
    assert_ne!(other.state, obs.state);

    let msg = chain(&robot.act(&[1.0, 2.0, 3.0]).unwrap_err());
    assert!(msg.contains("action") && msg.contains("3 values"), "{msg}");
    let msg = chain(&robot.act(&[f32::NAN, 2.0]).unwrap_err());
    assert!(msg.contains("finite"), "{msg}");

    // The worker goes away with the robot.
    let pid = robot.worker_pid();
    assert!(std::path::Path::new(&format!("/proc/{pid}")).exists());
    drop(robot);
    assert!(
        !std::path::Path::new(&format!("/proc/{pid}")).exists(),
        "worker {pid} outlived the robot"
    );
}

#[test]
fn renders_frames_of_the_configured_size() {
    let mut p = pusht("state");
    p.render = true;
    // gym-pusht draws the action marker with thickness int(size / 96): keep both sides >= 96.
    p.kwargs.insert("visualization_width".into(), 128.into());
    p.kwargs.insert("visualization_height".into(), 96.into());
    p.max_steps = Some(3);
    let mut robot = GymRobot::start(p).unwrap();
    assert_eq!(robot.spec().state_dim, 5);
    assert_eq!(robot.spec().frame_size, Some([96, 128]));
    let obs = robot.reset(1).unwrap();
    let img = obs.image.expect("frame with the observation");
    assert_eq!(
        (img.width, img.height, img.data.len()),
        (128, 96, 128 * 96 * 3)
    );
    // The goal region is drawn in LightGreen (144, 238, 144): some pixel must be green.
    assert!(img
        .data
        .chunks(3)
        .any(|p| p[1] > 200 && p[0] < 180 && p[2] < 180));
    let mut last = None;
    for _ in 0..3 {
        last = Some(robot.act(&[256.0, 256.0]).unwrap());
    }
    let last = last.unwrap();
    assert!(last.done, "max_steps = 3 ends the episode");
    assert!(last.observation.image.is_some(), "every step renders");
}

#[test]
fn wrong_env_id_is_a_clear_error() {
    let mut p = pusht("state");
    p.env_id = "gym_pusht/PushT-v99".into();
    let err = GymRobot::start(p).err().expect("must fail");
    let msg = chain(&err);
    assert!(matches!(err, GymError::Remote { .. }), "{msg}");
    assert!(
        msg.contains("make") && msg.contains("v99") && msg.contains("v0"),
        "{msg}"
    );

    let mut p = pusht("state");
    p.env_id = "no_such_package_xyz/Thing-v0".into();
    let msg = chain(&GymRobot::start(p).err().expect("must fail"));
    assert!(msg.contains("no_such_package_xyz"), "{msg}");

    let mut p = pusht("state");
    p.obs_keys = Some(vec!["agent_pos".into()]);
    let msg = chain(&GymRobot::start(p).err().expect("Box obs has no keys"));
    assert!(msg.contains("obs_keys") && msg.contains("Box"), "{msg}");

    let mut p = pusht("environment_state_agent_pos");
    p.obs_keys = Some(vec!["pixels".into()]);
    let msg = chain(&GymRobot::start(p).err().expect("no such key"));
    assert!(msg.contains("pixels") && msg.contains("agent_pos"), "{msg}");
}

#[test]
fn missing_python_is_a_clear_error() {
    let mut p = pusht("state");
    p.python = "/nonexistent/bin/python3".into();
    let err = GymRobot::start(p).err().expect("must fail");
    let msg = chain(&err);
    assert!(matches!(err, GymError::Spawn { .. }), "{msg}");
    assert!(
        msg.contains("/nonexistent/bin/python3") && msg.contains("not found"),
        "{msg}"
    );

    let mut p = pusht("state");
    p.worker = Some("/nonexistent/worker.py".into());
    let msg = chain(&GymRobot::start(p).err().expect("must fail"));
    assert!(msg.contains("/nonexistent/worker.py"), "{msg}");
}

#[test]
fn killed_worker_is_an_error_not_a_hang() {
    let mut robot = GymRobot::start(pusht("state")).unwrap();
    robot.reset(3).unwrap();
    let pid = robot.worker_pid();
    let st = Command::new("kill")
        .arg("-9")
        .arg(pid.to_string())
        .status()
        .unwrap();
    assert!(st.success());
    let err = robot.act(&[100.0, 100.0]).unwrap_err();
    let msg = chain(&err);
    assert!(msg.contains("exited") && msg.contains("step"), "{msg}");
    assert!(
        msg.contains("signal: 9") || msg.contains("SIGKILL"),
        "{msg}"
    );
    // Later calls fail at once too.
    let msg = chain(&robot.reset(0).unwrap_err());
    assert!(msg.contains("exited"), "{msg}");
}

#[test]
fn slow_env_times_out_and_is_killed() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("slowenv.py"),
        r#"
import time
import numpy as np
import gymnasium as gym
from gymnasium import spaces

class Slow(gym.Env):
    observation_space = spaces.Box(-1, 1, (3,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)
    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        print("noise on stdout must not break the protocol")
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}
    def step(self, action):
        time.sleep(30)
        return np.zeros(3, np.float32), 0.0, False, False, {}

gym.register("SlowEnv-v0", entry_point=Slow)
"#,
    )
    .unwrap();
    // A worker override that puts the module on sys.path and runs the shipped worker.
    let wrapper = dir.path().join("worker.py");
    std::fs::write(
        &wrapper,
        format!(
            "import runpy, sys\nsys.path.insert(0, {:?})\nrunpy.run_path({:?}, run_name='__main__')\n",
            dir.path().to_str().unwrap(),
            vadf_gym::DEFAULT_WORKER
        ),
    )
    .unwrap();
    let mut p = GymParams::new("SlowEnv-v0");
    p.python = python();
    p.worker = Some(wrapper);
    p.imports = Some(vec!["slowenv".into()]);
    p.timeout_s = 1.0;
    let mut robot = GymRobot::start(p).unwrap();
    assert_eq!(robot.spec().state_dim, 3);
    assert_eq!(robot.reset(5).unwrap().state.len(), 3);
    let pid = robot.worker_pid();
    // Without the timeout this step would return Ok after the env's 30 s sleep.
    let err = robot.act(&[0.5]).unwrap_err();
    let msg = chain(&err);
    assert!(msg.contains("did not answer `step`"), "{msg}");
    assert!(
        !std::path::Path::new(&format!("/proc/{pid}")).exists(),
        "timed-out worker was killed"
    );
}

#[test]
fn builds_from_toml_through_the_registry() {
    let reg = vadf_api::Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(18, 2, 16)).with_key("robot");
    let table: toml::Table = toml::from_str(&format!(
        r#"kind = "gym"
python = {:?}
env_id = "gym_pusht/PushT-v0"
kwargs = {{ obs_type = "environment_state_agent_pos", damping = 0.5 }}
obs_keys = ["environment_state", "agent_pos"]
max_steps = 50
control_hz = 10.0
name = "pusht"
timeout_s = 20.0
"#,
        python()
    ))
    .unwrap();
    reg.validate(&ctx, vadf_api::PluginKind::RobotIo, &table)
        .unwrap();
    let mut robot = reg.build_robot(&ctx, &table).unwrap();
    assert_eq!(robot.spec().name, "pusht");
    assert_eq!((robot.spec().state_dim, robot.spec().max_steps), (18, 50));
    assert_eq!(robot.reset(0).unwrap().state.len(), 18);
    robot.safe_stop().unwrap();

    for (key, value, needle) in [
        ("obs_key", toml::Value::from("x"), "obs_key"),
        ("timeout_s", toml::Value::from(0.0), "timeout_s"),
        ("max_steps", toml::Value::from(0), "max_steps"),
        ("env_id", toml::Value::from(" "), "env_id"),
    ] {
        let mut bad = table.clone();
        bad.insert(key.into(), value);
        let msg = reg
            .validate(&ctx, vadf_api::PluginKind::RobotIo, &bad)
            .unwrap_err()
            .to_string();
        assert!(msg.contains(needle), "{key}: {msg}");
    }
}
