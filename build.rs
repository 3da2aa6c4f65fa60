//! Records where libtorch is in the binaries (rpath), so `vadf` and the test
//! binaries start from a plain shell without `LD_LIBRARY_PATH`: torch-sys
//! says which library folder it linked against (`DEP_TCH_LIBTORCH_LIB`: the
//! torch wheel's `torch/lib` with `LIBTORCH_USE_PYTORCH=1`).
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
