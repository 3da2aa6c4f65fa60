//! A checkpoint's weights file (`model.safetensors`, `ema.safetensors`,
//! `optimizer.safetensors`) read as `vadf eval --checkpoint` and
//! `vadf train --resume` read it: the fuzz input is the whole file (header
//! length, JSON header, dtypes, shapes, offsets, data). Reading must end in
//! tensors that match their header or an error, never a panic or abort.
#![no_main]
use libfuzzer_sys::fuzz_target;
use vadf_runtime::checkpoint::read_tensors;

fuzz_target!(|data: &[u8]| {
    vadf_fuzz::caught_panics_are_errors();
    let path = vadf_fuzz::scratch("safetensors").join("model.safetensors");
    std::fs::write(&path, data).expect("write the file");
    if let Ok(tensors) = read_tensors(&path) {
        for (_, t) in &tensors {
            // Touch every element: a tensor whose storage is shorter than its
            // shape says would read out of bounds here.
            let _ = t.f_sum(t.kind());
        }
    }
});
