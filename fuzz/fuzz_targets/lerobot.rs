//! A LeRobot dataset (v2.1: `meta/info.json`, `episodes.jsonl`, one parquet
//! file per episode; v3.0: episodes and tasks as parquet, several episodes
//! per data file) read as `vadf train` reads it. The first input byte picks
//! the version's committed fixture; the rest replaces any of its files (see
//! `vadf_fuzz::replacements`). Reading must end in a buffer that holds
//! together or a `DataError`, with no path leaving the dataset root.
#![no_main]
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use vadf_data::{read_lerobot, LerobotKeys};

const MAX_BYTES: u64 = 64 << 20;
const VERSIONS: [&str; 2] = ["lerobot_v21", "lerobot_v30"];

fuzz_target!(|data: &[u8]| {
    vadf_fuzz::caught_panics_are_errors();
    static TREES: OnceLock<Vec<vadf_fuzz::Tree>> = OnceLock::new();
    let trees = TREES.get_or_init(|| {
        VERSIONS
            .iter()
            .map(|v| vadf_fuzz::Tree::read(&vadf_fuzz::fixture(v)))
            .collect()
    });
    let Some((&pick, rest)) = data.split_first() else {
        return;
    };
    let v = pick as usize % VERSIONS.len();
    let root = vadf_fuzz::scratch("lerobot").join(VERSIONS[v]);
    trees[v].write(&root, rest);
    if let Ok(b) = read_lerobot(&root, &LerobotKeys::default(), MAX_BYTES) {
        vadf_fuzz::check_buffer(&b);
    }
});
