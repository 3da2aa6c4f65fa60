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
            "--points",
            "64",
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
pc = root["data/point_cloud"]
assert pc.shape == (ends[-1], 64, 3) and pc.dtype == np.float32, (pc.shape, pc.dtype)
heights = np.array([0.005, 0.03, 0.05, 0.06, 0.08])
assert (np.abs(pc[:, :, 2:3] - heights).min(-1) < 1e-6).all(), np.unique(pc[:, :, 2])
assert (pc[:, :, :2] >= -0.05).all() and (pc[:, :, :2] <= 1.05).all()
# DP3's own layout, as its data scripts write it: xyz + rgb per point
dp3 = zarr.open(sys.argv[2], mode="w")
T = 7
dp3.create_dataset("data/state", data=np.arange(T * 9, dtype=np.float32).reshape(T, 9))
dp3.create_dataset("data/action", data=np.zeros((T, 4), np.float32))
cloud = np.random.default_rng(0).random((T, 16, 6)).astype(np.float32)
dp3.create_dataset("data/point_cloud", data=cloud, chunks=(2, 16, 6))
dp3.create_dataset("meta/episode_ends", data=np.array([3, 7], np.int64))
dp3.create_dataset("data/xyz", data=cloud[:, :, :3].reshape(T, 48))
print("ok", int(ends[-1]))
"#;
    let py = Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&out)
        .arg(dir.path().join("dp3.zarr"))
        .output()
        .expect("python3 of the venv (source scripts/env.sh)");
    assert!(
        py.status.success(),
        "python zarr check failed:\n{}\n{}",
        String::from_utf8_lossy(&py.stdout),
        String::from_utf8_lossy(&py.stderr)
    );
    assert!(String::from_utf8_lossy(&py.stdout).starts_with("ok "));

    // read back: the sim's clouds as the sim samples them, DP3's xyz without its colour
    use vadf_api::Dataset;
    let keys = |obs: &str| vadf_data::ZarrKeys {
        obs: vec![vadf_data::KeySpec::all(obs)],
        points: Some("point_cloud".into()),
        ..Default::default()
    };
    let ours = vadf_data::ZarrDataset::new(&out, keys("state"), None)
        .load()
        .unwrap();
    let clouds = ours.points.as_ref().unwrap();
    assert_eq!(clouds.len(), ours.len());
    for t in [0, ours.len() / 2, ours.len() - 1] {
        let want = vadf_sim::TaskKind::PickPlace
            .cloud_state(ours.state_row(t), 64)
            .unwrap();
        assert_eq!(clouds[t], want, "step {t}");
    }
    let not_clouds = vadf_data::ZarrKeys {
        points: Some("action".into()),
        ..Default::default()
    };
    let e = vadf_data::ZarrDataset::new(&out, not_clouds, None)
        .load()
        .unwrap_err()
        .to_string();
    assert!(e.contains("data/action") && e.contains("N, C]"), "{e}");
    let dp3 = vadf_data::ZarrDataset::new(dir.path().join("dp3.zarr"), keys("xyz"), None)
        .load()
        .unwrap();
    for (t, c) in dp3.points.as_ref().unwrap().iter().enumerate() {
        let flat: Vec<f32> = c.points.iter().flatten().copied().collect();
        assert_eq!(
            flat,
            dp3.state_row(t),
            "step {t}: xyz are the first three channels"
        );
    }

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
