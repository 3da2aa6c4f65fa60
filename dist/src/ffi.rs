//! The shim's C functions (shim/c10d_shim.cpp). Tensors are `at::Tensor*`,
//! what tch's `Tensor::as_ptr` returns; `err` receives a malloc'd message
//! freed with `vadf_dist_free_error`.
use std::os::raw::{c_char, c_int};

use tch::Tensor;
use torch_sys::C_tensor;

/// The shim's process group (opaque).
#[repr(C)]
pub struct VadfPg {
    _private: [u8; 0],
}

extern "C" {
    pub fn vadf_dist_free_error(err: *mut c_char);
    pub fn vadf_pg_new(
        host: *const c_char,
        port: u16,
        rank: c_int,
        world: c_int,
        timeout_ms: i64,
        interface_name: *const c_char,
        serve_store: c_int,
        err: *mut *mut c_char,
    ) -> *mut VadfPg;
    pub fn vadf_pg_free(pg: *mut VadfPg);
    pub fn vadf_pg_all_reduce(
        pg: *mut VadfPg,
        ts: *const *const C_tensor,
        n: usize,
        average: c_int,
        bucket_bytes: usize,
        err: *mut *mut c_char,
    ) -> c_int;
    pub fn vadf_pg_broadcast(
        pg: *mut VadfPg,
        ts: *const *const C_tensor,
        n: usize,
        root: c_int,
        bucket_bytes: usize,
        err: *mut *mut c_char,
    ) -> c_int;
    pub fn vadf_pg_barrier(pg: *mut VadfPg, err: *mut *mut c_char) -> c_int;
    pub fn vadf_pg_all_gather(
        pg: *mut VadfPg,
        input: *const C_tensor,
        outputs: *const *const C_tensor,
        err: *mut *mut c_char,
    ) -> c_int;
}

/// Takes the shim's error message (and frees it).
///
/// # Safety
/// `err` is null or a message the shim allocated, not yet freed.
pub unsafe fn take_error(err: *mut c_char) -> String {
    if err.is_null() {
        return "unknown error (no message)".into();
    }
    let s = std::ffi::CStr::from_ptr(err).to_string_lossy().into_owned();
    vadf_dist_free_error(err);
    s
}

/// The `at::Tensor*` of each tensor (valid while the tensors live).
pub fn raw(ts: &[Tensor]) -> Vec<*const C_tensor> {
    ts.iter().map(|t| t.as_ptr()).collect()
}
