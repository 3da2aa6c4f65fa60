//! Records where libtorch is in the binaries (rpath), so `vadf` and the test
//! binaries start from a plain shell without `LD_LIBRARY_PATH`: the torch
//! wheel's `torch/lib` in the virtualenv of this build (`VIRTUAL_ENV`, as
//! scripts/env.sh sets it), then the folder torch-sys linked against
//! (`DEP_TCH_LIBTORCH_LIB`, which a target dir shared by several checkouts
//! may have cached from another one's virtualenv).
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-env-changed=VIRTUAL_ENV");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Some(venv) = std::env::var_os("VIRTUAL_ENV") {
        let lib = PathBuf::from(venv).join("lib");
        let mut found: Vec<PathBuf> = std::fs::read_dir(&lib)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with("python"))
            .map(|e| e.path().join("site-packages/torch/lib"))
            .filter(|p| p.is_dir())
            .collect();
        found.sort();
        dirs.extend(found);
    }
    if let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        let lib = PathBuf::from(lib);
        if !dirs.contains(&lib) {
            dirs.push(lib);
        }
    }
    for d in dirs {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", d.display());
    }
}
