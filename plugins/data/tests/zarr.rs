//! The `zarr` dataset against stores written by Python zarr 2.x / numcodecs,
//! and our writer against Python zarr.
mod common;

use std::path::Path;
use std::process::Command;

use common::{chain, copy_dir, expected, fixtures, rows};
use vadf_api::testing::fixtures;
use vadf_api::{Dataset, EpisodeBuffer, RgbFrame};
use vadf_data::{
    read_replay_zarr, write_replay_zarr, DataError, KeySpec, ReplayKeys, ZarrDataset, ZarrKeys,
    DEFAULT_MAX_BYTES,
};

fn pusht_keys() -> ZarrKeys {
    ZarrKeys {
        obs: vec![
            KeySpec::all("keypoint"),
            KeySpec::parse("state[:2]").unwrap(),
        ],
        action: KeySpec::all("action"),
        image: Some("img".into()),
        points: None,
    }
}

fn check_against_expected(b: &EpisodeBuffer) {
    let ex = &expected()["zarr"];
    let ends: Vec<usize> = ex["episode_ends"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(b.episode_ends, ends);
    let kp = rows(&ex["keypoint"]);
    let st = rows(&ex["state"]);
    let act = rows(&ex["action"]);
    assert_eq!(b.state_dim, 20, "keypoint 9x2 flattened + state[:2]");
    assert_eq!(b.action_dim, 2);
    for t in 0..b.len() {
        let mut want = kp[t].clone();
        want.extend_from_slice(&st[t][..2]);
        assert_eq!(b.state_row(t), &want[..], "state row {t}");
        assert_eq!(b.action_row(t), &act[t][..], "action row {t}");
    }
    let img = rows(&ex["img"]);
    let shape: Vec<u64> = ex["img_shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let frames = b.frames.as_ref().expect("frames from data/img");
    assert_eq!(frames.len(), b.len());
    for (t, f) in frames.iter().enumerate() {
        assert_eq!((f.height as u64, f.width as u64), (shape[1], shape[2]));
        let want: Vec<u8> = img[t].iter().map(|&v| v as u8).collect();
        assert_eq!(f.data, want, "frame {t}");
    }
}

#[test]
fn reads_dp_replay_buffer_directory() {
    let b = read_replay_zarr(
        &fixtures().join("replay.zarr"),
        &pusht_keys(),
        DEFAULT_MAX_BYTES,
    )
    .unwrap();
    check_against_expected(&b);
}

#[test]
fn reads_dp_replay_buffer_zip() {
    let b = read_replay_zarr(
        &fixtures().join("replay.zarr.zip"),
        &pusht_keys(),
        DEFAULT_MAX_BYTES,
    )
    .unwrap();
    check_against_expected(&b);
}

#[test]
fn default_keys_and_column_table() {
    let p = fixtures().join("replay.zarr");
    let b = read_replay_zarr(&p, &ZarrKeys::default(), DEFAULT_MAX_BYTES).unwrap();
    assert_eq!(b.state_dim, 5);
    assert!(b.frames.is_none());
    let st = rows(&expected()["zarr"]["state"]);
    assert_eq!(b.state_row(7), &st[7][..]);

    #[derive(serde::Deserialize)]
    struct T {
        k: Vec<KeySpec>,
    }
    let t: T =
        toml::from_str(r#"k = [{ key = "state", columns = [2, 5] }, "keypoint[-2:]"]"#).unwrap();
    let keys = ZarrKeys {
        obs: t.k,
        ..ZarrKeys::default()
    };
    let b = read_replay_zarr(&p, &keys, DEFAULT_MAX_BYTES).unwrap();
    let kp = rows(&expected()["zarr"]["keypoint"]);
    assert_eq!(b.state_dim, 5);
    let mut want = st[3][2..5].to_vec();
    want.extend_from_slice(&kp[3][16..18]);
    assert_eq!(b.state_row(3), &want[..]);
}

#[test]
fn plugin_builds_from_toml_and_checks_dims() {
    let reg = vadf_api::Registry::with_builtins().unwrap();
    let dir = fixtures();
    let cfg = dir.join("config.toml"); // paths resolve against its folder; need not exist
    let ctx = |state_dim| {
        fixtures::context(&reg, fixtures::dims(state_dim, 2, 16))
            .with_file(cfg.clone())
            .with_key("data")
    };
    let table: toml::Table = toml::from_str(
        r#"kind = "zarr"
path = "replay.zarr"
obs_keys = ["keypoint", "state[:2]"]
action_key = "action"
image_key = "img""#,
    )
    .unwrap();
    let ds = reg.build_dataset(&ctx(20), &table).unwrap();
    assert!(ds.describe().contains("keypoint"));
    let b = ds.load().unwrap();
    assert_eq!(b.state_dim, 20);
    let demo = ds.demo(&b, 1);
    assert_eq!(demo.states.len(), 7);
    assert_eq!(demo.frames.len(), 7);

    let err = reg
        .build_dataset(&ctx(5), &table)
        .unwrap()
        .load()
        .unwrap_err();
    let msg = chain(&err);
    assert!(
        msg.contains("state_dim 20") && msg.contains("expects 5"),
        "{msg}"
    );

    let mut bad = table.clone();
    bad.insert("obs_key".into(), "state".into());
    let msg = reg
        .validate(&ctx(20), vadf_api::PluginKind::Dataset, &bad)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("obs_key"), "{msg}");
    let mut bad = table.clone();
    bad.insert(
        "obs_keys".into(),
        toml::Value::Array(vec!["state[x]".into()]),
    );
    let msg = reg
        .validate(&ctx(20), vadf_api::PluginKind::Dataset, &bad)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("state[x]"), "{msg}");
}

fn err_of(path: &Path, keys: &ZarrKeys) -> String {
    let e = read_replay_zarr(path, keys, DEFAULT_MAX_BYTES).unwrap_err();
    chain(&e)
}

#[test]
fn episode_ends_inconsistent_with_data() {
    let msg = err_of(&fixtures().join("bad_ends.zarr"), &pusht_keys());
    assert!(msg.contains("19 steps") && msg.contains("[16,"), "{msg}");
    assert!(msg.contains("episode_ends"), "{msg}");
}

#[test]
fn wrong_dtypes_are_named() {
    let msg = err_of(&fixtures().join("bad_dtypes.zarr"), &pusht_keys());
    assert!(
        msg.contains("meta/episode_ends") && msg.contains("<f8") && msg.contains("integer"),
        "{msg}"
    );

    // A bool action array in an otherwise good store.
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("r.zarr");
    copy_dir(&fixtures().join("replay.zarr"), &p);
    std::fs::remove_dir_all(p.join("data/action")).unwrap();
    copy_dir(
        &fixtures().join("bad_dtypes.zarr/data/action"),
        &p.join("data/action"),
    );
    let msg = err_of(&p, &pusht_keys());
    assert!(
        msg.contains("data/action") && msg.contains("|b1") && msg.contains("numeric"),
        "{msg}"
    );
}

#[test]
fn truncated_chunk_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("r.zarr");
    copy_dir(&fixtures().join("replay.zarr"), &p);
    let chunk = p.join("data/state/1.0");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() / 2]).unwrap();
    let msg = err_of(&p, &pusht_keys());
    assert!(msg.contains("data/state"), "{msg}");
    assert!(matches!(
        read_replay_zarr(&p, &pusht_keys(), DEFAULT_MAX_BYTES).unwrap_err(),
        DataError::Zarr { .. }
    ));
}

#[test]
fn missing_keys_list_what_exists() {
    let keys = ZarrKeys {
        obs: vec![KeySpec::all("keypoints")],
        ..ZarrKeys::default()
    };
    let msg = err_of(&fixtures().join("replay.zarr"), &keys);
    assert!(msg.contains("data/keypoints"), "{msg}");
    assert!(
        msg.contains("data/action, data/img, data/keypoint, data/state"),
        "{msg}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("r.zarr");
    copy_dir(&fixtures().join("replay.zarr"), &p);
    std::fs::remove_dir_all(p.join("meta")).unwrap();
    let msg = err_of(&p, &ZarrKeys::default());
    assert!(msg.contains("meta/episode_ends"), "{msg}");
    let msg = err_of(&tmp.path().join("nope.zarr"), &ZarrKeys::default());
    assert!(
        msg.contains("nope.zarr") && msg.contains("cannot open"),
        "{msg}"
    );
    let not_zip = tmp.path().join("x.zip");
    std::fs::write(&not_zip, b"hello").unwrap();
    let msg = err_of(&not_zip, &ZarrKeys::default());
    assert!(msg.contains("zip"), "{msg}");
    let keys = ZarrKeys {
        obs: vec![KeySpec::parse("state[5:]").unwrap()],
        ..ZarrKeys::default()
    };
    let msg = err_of(&fixtures().join("replay.zarr"), &keys);
    assert!(
        msg.contains("state[5:]") && msg.contains("5 columns"),
        "{msg}"
    );
    let keys = ZarrKeys {
        image: Some("state".into()),
        ..ZarrKeys::default()
    };
    let msg = err_of(&fixtures().join("replay.zarr"), &keys);
    assert!(
        msg.contains("data/state") && msg.contains("H, W, 3"),
        "{msg}"
    );
}

fn demo_buffer(frames: bool) -> EpisodeBuffer {
    let mut b = EpisodeBuffer {
        state_dim: 3,
        action_dim: 2,
        ..Default::default()
    };
    let mut t = 0.0f32;
    for len in [4usize, 6, 3] {
        let s: Vec<Vec<f32>> = (0..len)
            .map(|_| {
                t += 1.0;
                vec![t, -t * 0.5, t * 1e-3]
            })
            .collect();
        let a: Vec<Vec<f32>> = s.iter().map(|r| vec![r[0] + 0.25, r[1] * 2.0]).collect();
        b.push_episode(&s, &a).unwrap();
    }
    if frames {
        b.frames = Some(
            (0..b.len())
                .map(|i| {
                    RgbFrame::new(5, 4, (0..60).map(|j| ((i * 7 + j) % 256) as u8).collect())
                        .unwrap()
                })
                .collect(),
        );
    }
    b
}

#[test]
fn writer_round_trips_and_replaces_atomically() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("demos.zarr");
    // what a killed writer left (pid 4194999 cannot exist on Linux: dead)
    std::fs::create_dir_all(tmp.path().join(".demos.zarr.tmp-4194999-0/data")).unwrap();
    let b = demo_buffer(true);
    write_replay_zarr(&b, &p, &ReplayKeys::default()).unwrap();
    let keys = ZarrKeys {
        image: Some("img".into()),
        ..ZarrKeys::default()
    };
    let back = ZarrDataset::new(&p, keys.clone(), Some((3, 2)))
        .load()
        .unwrap();
    assert_eq!(back, b);

    // Replacing an existing store leaves only the new one, no temp dirs
    // (the killed writer's went first).
    let b2 = demo_buffer(false);
    write_replay_zarr(&b2, &p, &ReplayKeys::default()).unwrap();
    assert_eq!(
        read_replay_zarr(&p, &ZarrKeys::default(), DEFAULT_MAX_BYTES).unwrap(),
        b2
    );
    assert!(!p.join("data/img").exists());
    let names: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["demos.zarr".to_string()]);

    // Not a zarr store: refused, untouched.
    let other = tmp.path().join("notes");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("a.txt"), b"keep").unwrap();
    let msg = chain(&write_replay_zarr(&b, &other, &ReplayKeys::default()).unwrap_err());
    assert!(msg.contains("not a zarr store"), "{msg}");
    assert_eq!(std::fs::read(other.join("a.txt")).unwrap(), b"keep");

    // An inconsistent buffer is refused before anything is written.
    let mut bad = demo_buffer(false);
    bad.episode_ends = vec![4, 10, 14];
    let q = tmp.path().join("bad.zarr");
    assert!(write_replay_zarr(&bad, &q, &ReplayKeys::default()).is_err());
    assert!(!q.exists());
}

/// Our writer's output opened by Python zarr 2.x, as DP's `ReplayBuffer` does.
#[test]
fn python_zarr_opens_our_store() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("demos.zarr");
    let b = demo_buffer(true);
    write_replay_zarr(&b, &p, &ReplayKeys::default()).unwrap();
    let script = r#"
import json, sys
import numpy as np
import zarr
root = zarr.open(sys.argv[1], mode="r")
assert set(root.group_keys()) == {"data", "meta"}, list(root.group_keys())
data, meta = root["data"], root["meta"]
assert sorted(data.array_keys()) == ["action", "img", "state"], sorted(data.array_keys())
ends = meta["episode_ends"][:]
assert ends.dtype == np.int64, ends.dtype
n = int(ends[-1])
assert data["state"].dtype == np.float32 and data["state"].shape == (n, 3), (data["state"].dtype, data["state"].shape)
assert data["action"].dtype == np.float32 and data["action"].shape == (n, 2)
assert data["img"].dtype == np.uint8 and data["img"].shape == (n, 4, 5, 3), data["img"].shape
assert np.all(np.diff(ends) > 0) and ends[0] > 0
assert data["state"].compressor.cname == "lz4", data["state"].compressor
print(json.dumps({"ends": ends.tolist(), "state": data["state"][:].tolist(),
                  "action": data["action"][:].tolist(), "img": data["img"][:].reshape(n, -1).tolist()}))
"#;
    let python = std::env::var("VADF_PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&python)
        .arg("-c")
        .arg(script)
        .arg(&p)
        .output()
        .expect("python3 on PATH (source scripts/env.sh for the venv with zarr 2.18)");
    assert!(
        out.status.success(),
        "python zarr failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ends: Vec<usize> = v["ends"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(ends, b.episode_ends);
    let st: Vec<f32> = rows(&v["state"]).concat();
    assert_eq!(st, b.state);
    let ac: Vec<f32> = rows(&v["action"]).concat();
    assert_eq!(ac, b.action);
    let img: Vec<Vec<f32>> = rows(&v["img"]);
    for (t, f) in b.frames.as_ref().unwrap().iter().enumerate() {
        let got: Vec<u8> = img[t].iter().map(|&x| x as u8).collect();
        assert_eq!(got, f.data, "frame {t}");
    }
}

/// A `.zip` made with deflate (`zip -r` / `zipfile.ZIP_DEFLATED`), not zarr's stored ZipStore.
#[test]
fn reads_deflated_zip() {
    let tmp = tempfile::tempdir().unwrap();
    let z = tmp.path().join("replay.zarr.zip");
    let script = r#"
import os, sys, zipfile
src, dst = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as zf:
    for d, _, files in os.walk(src):
        for f in files:
            p = os.path.join(d, f)
            zf.write(p, os.path.relpath(p, src))
"#;
    let python = std::env::var("VADF_PYTHON").unwrap_or_else(|_| "python3".into());
    let st = Command::new(python)
        .arg("-c")
        .arg(script)
        .arg(fixtures().join("replay.zarr"))
        .arg(&z)
        .status()
        .expect("python3 on PATH");
    assert!(st.success());
    let b = read_replay_zarr(&z, &pusht_keys(), DEFAULT_MAX_BYTES).unwrap();
    check_against_expected(&b);
}
