//! Compiles the c10d shim against the headers of the libtorch torch-sys
//! linked (`DEP_TCH_LIBTORCH_LIB`, the wheel's `torch/lib`; its headers are
//! in `../include`), with the C++ ABI torch-sys used (`LIBTORCH_CXX11_ABI`,
//! default 1 as the PyPI wheels since torch 2.7), plus the declarations of
//! the gloo names the wheel's headers mention (shim/gloo/README.md).
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=shim");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    let lib = PathBuf::from(
        std::env::var_os("DEP_TCH_LIBTORCH_LIB")
            .expect("torch-sys exports the libtorch folder it linked (DEP_TCH_LIBTORCH_LIB)"),
    );
    let include = lib
        .parent()
        .map(|p| p.join("include"))
        .filter(|p| p.join("torch/csrc/distributed/c10d/ProcessGroupGloo.hpp").is_file())
        .unwrap_or_else(|| {
            panic!(
                "no c10d headers next to {} (include/torch/csrc/distributed/c10d): \
                 vadf-dist needs a libtorch built with distributed support, as the PyPI torch wheel is",
                lib.display()
            )
        });
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include("shim")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .define("USE_C10D_GLOO", None)
        .file("shim/c10d_shim.cpp")
        .compile("vadf_c10d");
}
