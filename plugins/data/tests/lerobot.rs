//! The `lerobot` dataset against v2.1 and v3.0 layouts written with pyarrow.
mod common;

use std::path::Path;

use common::{chain, copy_dir, expected, fixtures, rows};
use vadf_api::EpisodeBuffer;
use vadf_data::{read_lerobot, DataError, KeySpec, LerobotKeys, DEFAULT_MAX_BYTES};

fn keys() -> LerobotKeys {
    LerobotKeys {
        state: vec![
            KeySpec::all("observation.environment_state"),
            KeySpec::all("observation.state"),
        ],
        action: KeySpec::all("action"),
        image: None,
    }
}

fn check(b: &EpisodeBuffer) {
    let ex = &expected()["lerobot"];
    let lens: Vec<usize> = ex["lengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let mut ends = Vec::new();
    let mut acc = 0;
    for l in lens {
        acc += l;
        ends.push(acc);
    }
    assert_eq!(b.episode_ends, ends);
    let env = rows(&ex["observation.environment_state"]);
    let st = rows(&ex["observation.state"]);
    let act = rows(&ex["action"]);
    assert_eq!((b.state_dim, b.action_dim), (6, 2));
    for t in 0..b.len() {
        let mut want = env[t].clone();
        want.extend_from_slice(&st[t]);
        assert_eq!(b.state_row(t), &want[..], "row {t}");
        assert_eq!(b.action_row(t), &act[t][..], "row {t}");
    }
}

#[test]
fn reads_v21() {
    check(&read_lerobot(&fixtures().join("lerobot_v21"), &keys(), DEFAULT_MAX_BYTES).unwrap());
}

#[test]
fn reads_v30_many_episodes_per_file() {
    check(&read_lerobot(&fixtures().join("lerobot_v30"), &keys(), DEFAULT_MAX_BYTES).unwrap());
}

#[test]
fn slices_and_defaults() {
    let b = read_lerobot(
        &fixtures().join("lerobot_v30"),
        &LerobotKeys::default(),
        DEFAULT_MAX_BYTES,
    )
    .unwrap();
    assert_eq!(b.state_dim, 2);
    let k = LerobotKeys {
        state: vec![KeySpec::parse("observation.environment_state[1:3]").unwrap()],
        action: KeySpec::parse("action[-1]").unwrap(),
        image: None,
    };
    let b = read_lerobot(&fixtures().join("lerobot_v21"), &k, DEFAULT_MAX_BYTES).unwrap();
    let env = rows(&expected()["lerobot"]["observation.environment_state"]);
    let act = rows(&expected()["lerobot"]["action"]);
    assert_eq!((b.state_dim, b.action_dim), (2, 1));
    assert_eq!(b.state_row(5), &env[5][1..3]);
    assert_eq!(b.action_row(5), &act[5][1..]);
}

fn err(root: &Path, k: &LerobotKeys) -> (DataError, String) {
    let e = read_lerobot(root, k, DEFAULT_MAX_BYTES).unwrap_err();
    let s = chain(&e);
    (e, s)
}

#[test]
fn missing_feature_lists_features() {
    let k = LerobotKeys {
        state: vec![KeySpec::all("observation.images.top")],
        ..keys()
    };
    let (e, msg) = err(&fixtures().join("lerobot_v21"), &k);
    assert!(matches!(e, DataError::MissingKey { .. }), "{msg}");
    assert!(
        msg.contains("observation.images.top") && msg.contains("observation.environment_state"),
        "{msg}"
    );
}

#[test]
fn episode_lengths_must_match_metadata() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("v21");
    copy_dir(&fixtures().join("lerobot_v21"), &root);
    let p = root.join("meta/episodes.jsonl");
    let text = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, text.replace("\"length\": 6", "\"length\": 7")).unwrap();
    let (_, msg) = err(&root, &keys());
    assert!(
        msg.contains("episode 1 has 6 rows") && msg.contains("length 7"),
        "{msg}"
    );

    // An episode listed in the metadata whose file is gone.
    std::fs::write(&p, text).unwrap();
    std::fs::remove_file(root.join("data/chunk-000/episode_000002.parquet")).unwrap();
    let (_, msg) = err(&root, &keys());
    assert!(msg.contains("episode_000002.parquet"), "{msg}");
}

#[test]
fn truncated_parquet_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("v30");
    copy_dir(&fixtures().join("lerobot_v30"), &root);
    let f = root.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() - 40]).unwrap();
    let (e, msg) = err(&root, &keys());
    assert!(matches!(e, DataError::Parquet { .. }), "{msg}");
    assert!(msg.contains("file-000.parquet"), "{msg}");
}

#[test]
fn wrong_dtypes_and_versions() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("v30");
    copy_dir(&fixtures().join("lerobot_v30"), &root);
    let p = root.join("meta/info.json");
    let text = std::fs::read_to_string(&p).unwrap();
    let mut info: serde_json::Value = serde_json::from_str(&text).unwrap();
    info["features"]["action"]["dtype"] = "video".into();
    std::fs::write(&p, info.to_string()).unwrap();
    let (e, msg) = err(&root, &keys());
    assert!(matches!(e, DataError::Dtype { .. }), "{msg}");
    assert!(msg.contains("`action`") && msg.contains("video"), "{msg}");

    // Declared shape disagreeing with the data.
    info["features"]["action"]["dtype"] = "float32".into();
    info["features"]["action"]["shape"] = serde_json::json!([3]);
    std::fs::write(&p, info.to_string()).unwrap();
    let (_, msg) = err(&root, &keys());
    assert!(
        msg.contains("2 values") && msg.contains("3 values"),
        "{msg}"
    );

    info["features"]["action"]["shape"] = serde_json::json!([2]);
    info["codebase_version"] = "v1.6".into();
    std::fs::write(&p, info.to_string()).unwrap();
    let (_, msg) = err(&root, &keys());
    assert!(msg.contains("v1.6") && msg.contains("v3.0"), "{msg}");

    let (_, msg) = err(&tmp.path().join("nothing"), &keys());
    assert!(msg.contains("meta/info.json"), "{msg}");
}
