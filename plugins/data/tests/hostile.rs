//! Hostile files: sizes, shapes and paths a dataset declares that it cannot
//! hold, or that leave its root. Each is a clear error, never an allocation of
//! what the file says (an abort) or a read outside the dataset.
mod common;

use std::path::{Path, PathBuf};

use common::{chain, copy_dir, fixtures};
use vadf_api::testing::fixtures as api_fixtures;
use vadf_data::{
    read_lerobot, read_replay_zarr, DataError, KeySpec, LerobotKeys, ZarrKeys, DEFAULT_MAX_BYTES,
};

/// A copy of the fixture replay buffer in a temporary directory.
fn replay_copy() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("r.zarr");
    copy_dir(&fixtures().join("replay.zarr"), &p);
    (tmp, p)
}

/// Rewrites `key` of the `.zarray` JSON of array `array` in store `p`.
fn set_zarray(p: &Path, array: &str, key: &str, v: serde_json::Value) {
    let f = p.join(array).join(".zarray");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
    m[key] = v;
    std::fs::write(&f, m.to_string()).unwrap();
}

fn zarr_err(p: &Path, max_bytes: u64) -> (DataError, String) {
    let e = read_replay_zarr(p, &ZarrKeys::default(), max_bytes).unwrap_err();
    let s = chain(&e);
    (e, s)
}

#[test]
fn zarray_shape_past_the_cap_is_refused() {
    let (_t, p) = replay_copy();
    set_zarray(
        &p,
        "meta/episode_ends",
        "shape",
        serde_json::json!([1_000_000_000_000u64]),
    );
    let (e, msg) = zarr_err(&p, DEFAULT_MAX_BYTES);
    assert!(matches!(e, DataError::OverCap { .. }), "{msg}");
    assert!(
        msg.contains("r.zarr")
            && msg.contains("meta/episode_ends")
            && msg.contains("8000000000000 bytes")
            && msg.contains(&format!("max_bytes = {DEFAULT_MAX_BYTES}"))
            && msg.contains("[dataset]"),
        "{msg}"
    );

    // A per-step axis of 1e12 values, and a product past 64 bits.
    let (_t, p) = replay_copy();
    set_zarray(
        &p,
        "data/state",
        "shape",
        serde_json::json!([16, 1_000_000_000_000u64]),
    );
    let (e, msg) = zarr_err(&p, DEFAULT_MAX_BYTES);
    assert!(matches!(e, DataError::OverCap { .. }), "{msg}");
    assert!(msg.contains("data/state"), "{msg}");
    set_zarray(
        &p,
        "data/state",
        "shape",
        serde_json::json!([16, u64::MAX / 2]),
    );
    let (_, msg) = zarr_err(&p, DEFAULT_MAX_BYTES);
    assert!(msg.contains("overflows"), "{msg}");
}

#[test]
fn shape_beyond_the_stored_chunks_is_refused() {
    // 6.4 GB declared (under the default cap) over 408 stored bytes.
    let (_t, p) = replay_copy();
    set_zarray(
        &p,
        "data/state",
        "shape",
        serde_json::json!([16, 100_000_000u64]),
    );
    let (_, msg) = zarr_err(&p, DEFAULT_MAX_BYTES);
    assert!(
        msg.contains("data/state") && msg.contains("hold only 408 bytes"),
        "{msg}"
    );
}

#[test]
fn zero_dimensions_are_refused() {
    let (_t, p) = replay_copy();
    set_zarray(&p, "data/state", "shape", serde_json::json!([16, 0]));
    let (_, msg) = zarr_err(&p, DEFAULT_MAX_BYTES);
    assert!(
        msg.contains("data/state") && msg.contains("size 0 on axis 1"),
        "{msg}"
    );
}

#[test]
fn chunk_larger_than_the_cap_is_refused() {
    let (_t, p) = replay_copy();
    set_zarray(
        &p,
        "data/state",
        "chunks",
        serde_json::json!([1_000_000_000u64, 5]),
    );
    let (e, msg) = zarr_err(&p, DEFAULT_MAX_BYTES);
    assert!(matches!(e, DataError::OverCap { .. }), "{msg}");
    assert!(msg.contains("a chunk of `data/state`"), "{msg}");
}

#[test]
fn blosc_header_claiming_2_gib_is_refused() {
    let (_t, p) = replay_copy();
    let chunk = p.join("data/state/0.0");
    let mut bytes = std::fs::read(&chunk).unwrap();
    // blosc v1 header: nbytes (decoded size) at 4..8
    bytes[4..8].copy_from_slice(&0x7FFF_0000u32.to_le_bytes());
    std::fs::write(&chunk, &bytes).unwrap();
    let (e, msg) = zarr_err(&p, DEFAULT_MAX_BYTES);
    assert!(matches!(e, DataError::Zarr { .. }), "{msg}");
    assert!(
        msg.contains("data/state/0.0")
            && msg.contains("2147418112 decoded bytes")
            && msg.contains("has 120"),
        "{msg}"
    );
}

/// Offset of the central directory record of `name` in zip `bytes`.
fn central_record(bytes: &[u8], name: &str) -> usize {
    (0..bytes.len() - 46)
        .find(|&i| {
            bytes[i..i + 4] == [0x50, 0x4b, 0x01, 0x02] && {
                let n = u16::from_le_bytes([bytes[i + 28], bytes[i + 29]]) as usize;
                bytes.get(i + 46..i + 46 + n) == Some(name.as_bytes())
            }
        })
        .expect("entry in the central directory")
}

/// The fixture zip store with the central directory record of `name` patched.
fn forged_zip(dir: &Path, name: &str, method: u16, uncompressed: u32) -> PathBuf {
    let mut bytes = std::fs::read(fixtures().join("replay.zarr.zip")).unwrap();
    let r = central_record(&bytes, name);
    bytes[r + 10..r + 12].copy_from_slice(&method.to_le_bytes());
    bytes[r + 24..r + 28].copy_from_slice(&uncompressed.to_le_bytes());
    let z = dir.join("forged.zarr.zip");
    std::fs::write(&z, bytes).unwrap();
    z
}

#[test]
fn zip_entry_with_forged_size_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let z = forged_zip(tmp.path(), "data/state/0.0", 0, 0xFFFF_FFF0);
    let (e, msg) = zarr_err(&z, DEFAULT_MAX_BYTES);
    assert!(matches!(e, DataError::Inconsistent { .. }), "{msg}");
    assert!(
        msg.contains("forged.zarr.zip")
            && msg.contains("data/state/0.0")
            && msg.contains("4294967280 bytes for its 136 stored bytes"),
        "{msg}"
    );
    // Deflated, declaring more than deflate can give.
    let z = forged_zip(tmp.path(), "meta/episode_ends/.zarray", 8, 0xFFFF_FFF0);
    let (_, msg) = zarr_err(&z, DEFAULT_MAX_BYTES);
    assert!(
        msg.contains("meta/episode_ends/.zarray") && msg.contains("more than deflate"),
        "{msg}"
    );
    // A genuine zip under a cap smaller than one of its entries.
    let (e, msg) = zarr_err(&fixtures().join("replay.zarr.zip"), 100);
    assert!(matches!(e, DataError::OverCap { .. }), "{msg}");
    assert!(
        msg.contains("zip entry") && msg.contains("max_bytes = 100"),
        "{msg}"
    );
}

#[test]
fn max_bytes_key_caps_and_is_validated() {
    let reg = vadf_api::Registry::with_builtins().unwrap();
    let ctx = api_fixtures::context(&reg, api_fixtures::dims(5, 2, 16))
        .with_file(fixtures().join("config.toml"))
        .with_key("dataset");
    let table = |extra: &str| -> toml::Table {
        format!("kind = \"zarr\"\npath = \"replay.zarr\"\n{extra}")
            .parse()
            .unwrap()
    };
    // episode_ends 24 bytes, then data/state 320: over 300
    let ds = reg.build_dataset(&ctx, &table("max_bytes = 300")).unwrap();
    let msg = chain(&ds.load().unwrap_err());
    assert!(
        msg.contains("data/state")
            && msg.contains("with the 24 bytes read before it that is 344")
            && msg.contains("max_bytes = 300")
            && msg.contains("raise `max_bytes`"),
        "{msg}"
    );
    assert!(reg
        .build_dataset(&ctx, &table("max_bytes = 1_000_000"))
        .unwrap()
        .load()
        .is_ok());
    for bad in ["max_bytes = 0", "max_bytes = -1", "max_bytes = \"8GiB\""] {
        let msg = reg
            .validate(&ctx, vadf_api::PluginKind::Dataset, &table(bad))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("dataset.max_bytes"), "{bad}: {msg}");
    }
    let lerobot: toml::Table = "kind = \"lerobot\"\npath = \"lerobot_v21\"\nmax_bytes = 0"
        .parse()
        .unwrap();
    let msg = reg
        .validate(&ctx, vadf_api::PluginKind::Dataset, &lerobot)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("dataset.max_bytes"), "{msg}");
}

// ------------------------------------------------------------------ LeRobot --

fn lerobot_keys() -> LerobotKeys {
    LerobotKeys {
        state: vec![KeySpec::all("observation.state")],
        action: KeySpec::all("action"),
        image: None,
    }
}

/// A copy of fixture `name` under `dir`, and its info.json.
fn lerobot_copy(dir: &Path, name: &str) -> (PathBuf, serde_json::Value) {
    let root = dir.join(name);
    copy_dir(&fixtures().join(name), &root);
    let text = std::fs::read_to_string(root.join("meta/info.json")).unwrap();
    (root, serde_json::from_str(&text).unwrap())
}

fn write_info(root: &Path, info: &serde_json::Value) {
    std::fs::write(root.join("meta/info.json"), info.to_string()).unwrap();
}

fn lerobot_err(root: &Path, max_bytes: u64) -> (DataError, String) {
    let e = read_lerobot(root, &lerobot_keys(), max_bytes).unwrap_err();
    let s = chain(&e);
    (e, s)
}

#[test]
fn lerobot_feature_shapes_are_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, mut info) = lerobot_copy(tmp.path(), "lerobot_v30");
    let big = 1_000_000_000_000_000u64;
    info["features"]["action"]["shape"] = serde_json::json!([big, big]);
    write_info(&root, &info);
    let (_, msg) = lerobot_err(&root, DEFAULT_MAX_BYTES);
    assert!(
        msg.contains("`action`") && msg.contains("overflows"),
        "{msg}"
    );

    info["features"]["action"]["shape"] = serde_json::json!([3_000_000_000u64]);
    write_info(&root, &info);
    let (e, msg) = lerobot_err(&root, DEFAULT_MAX_BYTES);
    assert!(matches!(e, DataError::OverCap { .. }), "{msg}");
    assert!(
        msg.contains("info.json") && msg.contains("`action`"),
        "{msg}"
    );

    info["features"]["action"]["shape"] = serde_json::json!([0]);
    write_info(&root, &info);
    let (_, msg) = lerobot_err(&root, DEFAULT_MAX_BYTES);
    assert!(msg.contains("size 0"), "{msg}");
}

#[test]
fn lerobot_parquet_sizes_count_against_the_cap() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, info) = lerobot_copy(tmp.path(), "lerobot_v30");
    // only what is read, so that info.json stays under the cap
    let f = &info["features"];
    let small = serde_json::json!({
        "codebase_version": "v3.0",
        "features": {"observation.state": f["observation.state"], "action": f["action"]},
    });
    write_info(&root, &small);
    let (e, msg) = lerobot_err(&root, 300);
    assert!(matches!(e, DataError::OverCap { .. }), "{msg}");
    assert!(
        msg.contains(".parquet") && msg.contains("max_bytes = 300"),
        "{msg}"
    );
}

#[test]
fn lerobot_chunks_size_and_template_widths_are_bounded() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, mut info) = lerobot_copy(tmp.path(), "lerobot_v21");
    for bad in [serde_json::json!(0), serde_json::json!(u64::MAX)] {
        info["chunks_size"] = bad.clone();
        write_info(&root, &info);
        let (_, msg) = lerobot_err(&root, DEFAULT_MAX_BYTES);
        assert!(
            msg.contains("chunks_size") && msg.contains("positive"),
            "{bad}: {msg}"
        );
    }
    info["chunks_size"] = serde_json::json!(1000);
    info["data_path"] =
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:01000000000000d}.parquet".into();
    write_info(&root, &info);
    let (_, msg) = lerobot_err(&root, DEFAULT_MAX_BYTES);
    assert!(
        msg.contains("data_path") && msg.contains("at most 32"),
        "{msg}"
    );
}

#[test]
fn lerobot_data_path_stays_inside_the_root() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, mut info) = lerobot_copy(tmp.path(), "lerobot_v21");
    // The episode files also exist outside the root: they must not be read.
    copy_dir(&root.join("data"), &tmp.path().join("outside"));
    let abs = tmp
        .path()
        .join("outside/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet");
    for template in [
        "../outside/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".to_string(),
        "data/../../outside/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into(),
        abs.to_str().unwrap().to_string(),
    ] {
        info["data_path"] = template.clone().into();
        write_info(&root, &info);
        let (_, msg) = lerobot_err(&root, DEFAULT_MAX_BYTES);
        assert!(
            msg.contains("data_path") && msg.contains("inside the dataset root"),
            "{template}: {msg}"
        );
    }
}

#[cfg(unix)]
#[test]
fn lerobot_symlinks_out_of_the_root_are_refused() {
    use std::os::unix::fs::symlink;
    let tmp = tempfile::tempdir().unwrap();
    let (root, _) = lerobot_copy(tmp.path(), "lerobot_v30");
    let outside = tmp.path().join("elsewhere");
    std::fs::rename(root.join("data/chunk-000"), &outside).unwrap();
    symlink(&outside, root.join("data/chunk-000")).unwrap();
    let (_, msg) = lerobot_err(&root, DEFAULT_MAX_BYTES);
    assert!(
        msg.contains("elsewhere/file-00") && msg.contains("outside the dataset root"),
        "{msg}"
    );

    // huggingface_hub's cache: snapshot files are symlinks into the repo's blobs/.
    let repo = tmp.path().join("datasets--lerobot--x");
    let snap = repo.join("snapshots/0123abcd");
    copy_dir(&fixtures().join("lerobot_v30"), &snap);
    std::fs::create_dir_all(repo.join("blobs")).unwrap();
    let f = snap.join("data/chunk-000/file-000.parquet");
    std::fs::rename(&f, repo.join("blobs/feedbeef")).unwrap();
    symlink("../../../../blobs/feedbeef", &f).unwrap();
    let b = read_lerobot(&snap, &lerobot_keys(), DEFAULT_MAX_BYTES).unwrap();
    assert_eq!(b.len(), 13);
}

/// Runs `read` on `case` on a thread of its own: its result, or a panic if
/// it is still reading after 20 s.
fn bounded<T: Send + 'static>(
    case: &Path,
    read: impl FnOnce(PathBuf) -> Result<T, DataError> + Send + 'static,
) -> Result<T, DataError> {
    let (tx, rx) = std::sync::mpsc::channel();
    let p = case.to_path_buf();
    std::thread::spawn(move || {
        let _ = tx.send(read(p));
    });
    rx.recv_timeout(std::time::Duration::from_secs(20))
        .unwrap_or_else(|_| panic!("{} still reading after 20 s", case.display()))
}

/// The cases a fuzz target found (tests/fixtures/fuzz/<target>/, each a
/// store, file or dataset as the reader sees it).
fn fuzz_cases(target: &str) -> Vec<PathBuf> {
    let dir = fixtures().join("../fuzz").join(target);
    let cases: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert!(!cases.is_empty(), "no cases under {}", dir.display());
    cases
}

/// What the fuzzers found ends in an error naming the file, in bounded time,
/// without a panic reaching the caller.
#[test]
fn what_the_fuzzers_found_ends_in_an_error_in_bounded_time() {
    for case in fuzz_cases("zarr_zip") {
        let e = bounded(&case, |p| {
            read_replay_zarr(&p, &ZarrKeys::default(), DEFAULT_MAX_BYTES)
        })
        .expect_err("a fuzz-found input must be refused");
        assert!(
            chain(&e).contains("not a readable zip store"),
            "{}: {}",
            case.display(),
            chain(&e)
        );
    }
    for case in fuzz_cases("lerobot") {
        let e = bounded(&case, |p| {
            read_lerobot(&p, &lerobot_keys(), DEFAULT_MAX_BYTES)
        })
        .expect_err("a fuzz-found input must be refused");
        assert!(
            matches!(e, DataError::Parquet { .. }) && chain(&e).contains("file-000.parquet"),
            "{}: {}",
            case.display(),
            chain(&e)
        );
    }
}
