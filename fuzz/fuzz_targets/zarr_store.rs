//! A Diffusion Policy replay buffer (Zarr v2 directory store: `.zgroup`,
//! `.zarray`, blosc chunks) read as `vadf train` reads it: the committed
//! fixture store with any of its files replaced by fuzz input (see
//! `vadf_fuzz::replacements`), so each run mutates one store at a time.
//! Reading must end in an `Ok` buffer that holds together or a `DataError`,
//! never a panic or an allocation the cap would not allow.
#![no_main]
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use vadf_data::{read_replay_zarr, KeySpec, ZarrKeys};

/// The cap on declared sizes (the default is 8 GiB): a fuzzed header may not
/// make the reader allocate more than this.
const MAX_BYTES: u64 = 64 << 20;

fuzz_target!(|data: &[u8]| {
    vadf_fuzz::caught_panics_are_errors();
    static TREE: OnceLock<vadf_fuzz::Tree> = OnceLock::new();
    let tree = TREE.get_or_init(|| vadf_fuzz::Tree::read(&vadf_fuzz::fixture("replay.zarr")));
    let store = vadf_fuzz::scratch("zarr").join("replay.zarr");
    tree.write(&store, data);
    let keys = ZarrKeys {
        obs: vec![
            KeySpec::all("keypoint"),
            KeySpec::parse("state[:2]").unwrap(),
        ],
        action: KeySpec::all("action"),
        image: Some("img".into()),
    };
    if let Ok(b) = read_replay_zarr(&store, &keys, MAX_BYTES) {
        vadf_fuzz::check_buffer(&b);
    }
});
