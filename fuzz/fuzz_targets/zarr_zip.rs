//! A replay buffer as a zip store (`*.zarr.zip`, as zarr's `ZipStore` and
//! `zip -r` write it): the fuzz input is the whole zip file (central
//! directory, entry sizes, deflate streams and the Zarr files inside).
//! Reading must end in a buffer that holds together or a `DataError`.
#![no_main]
use libfuzzer_sys::fuzz_target;
use vadf_data::{read_replay_zarr, ZarrKeys};

/// The cap on declared sizes: a forged `uncompressed_size` may not pass it.
const MAX_BYTES: u64 = 64 << 20;

fuzz_target!(|data: &[u8]| {
    vadf_fuzz::caught_panics_are_errors();
    let path = vadf_fuzz::scratch("zip").join("replay.zarr.zip");
    std::fs::write(&path, data).expect("write the zip");
    if let Ok(b) = read_replay_zarr(&path, &ZarrKeys::default(), MAX_BYTES) {
        vadf_fuzz::check_buffer(&b);
    }
});
