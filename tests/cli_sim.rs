//! `vadf sim demos` writes a replay buffer that Python's zarr (DP's format) opens.
use std::process::Command;

#[test]
fn sim_demos_open_in_python_zarr_with_the_dp_layout() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos.zarr");
    let run = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .args([
            "sim",
            "demos",
            "--task",
            "pick-place",
            "--episodes",
            "3",
            "--seed",
            "5",
            "--frames",
            "--image-size",
            "32",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let script = r#"
import sys, zarr, numpy as np
root = zarr.open(sys.argv[1], mode="r")
ends = root["meta/episode_ends"][:]
state, action, img = root["data/state"], root["data/action"], root["data/img"]
assert len(ends) == 3, ends
assert np.all(np.diff(ends) > 0) and ends[0] > 0, ends
assert state.shape == (ends[-1], 8), state.shape
assert action.shape == (ends[-1], 3), action.shape
assert img.shape == (ends[-1], 32, 32, 3) and img.dtype == np.uint8, (img.shape, img.dtype)
assert np.isfinite(state[:]).all() and (action[:, :2] >= 0).all() and (action[:, :2] <= 1).all()
print("ok", int(ends[-1]))
"#;
    let py = Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&out)
        .output()
        .expect("python3 of the venv (source scripts/env.sh)");
    assert!(
        py.status.success(),
        "python zarr check failed:\n{}\n{}",
        String::from_utf8_lossy(&py.stdout),
        String::from_utf8_lossy(&py.stderr)
    );
    assert!(String::from_utf8_lossy(&py.stdout).starts_with("ok "));

    let bad = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .args(["sim", "demos", "--task", "stack-blocks", "--out"])
        .arg(dir.path().join("x.zarr"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(
        e.contains("stack-blocks") && e.contains("pick-place"),
        "{e}"
    );
}
