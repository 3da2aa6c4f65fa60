//! Bakes the facts the dynamic-plugin ABI check compares into the crate:
//! rustc version, target triple, libtorch version and the ABI fingerprint of
//! this crate's own code (so two builds of "the same version" with different
//! trait definitions still refuse each other; doc edits do not count).
use std::path::Path;
use std::process::Command;

// `fingerprint_source` is for the crate's tests.
#[allow(dead_code)]
#[path = "src/fingerprint.rs"]
mod fingerprint;

fn main() {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let rustc_version = Command::new(&rustc)
        .arg("--version")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=VADF_RUSTC_VERSION={rustc_version}");
    println!(
        "cargo:rustc-env=VADF_TARGET={}",
        std::env::var("TARGET").unwrap_or_default()
    );
    println!("cargo:rustc-env=VADF_TORCH_VERSION={}", torch_version());
    let fingerprint = fingerprint::fingerprint_dir(Path::new("src"))
        .unwrap_or_else(|e| panic!("reading vadf-api/src for the ABI fingerprint: {e}"));
    println!("cargo:rustc-env=VADF_API_FINGERPRINT={fingerprint:016x}");
    for var in [
        "LIBTORCH",
        "LIBTORCH_USE_PYTORCH",
        "PYTHON_SYS_EXECUTABLE",
        "RUSTC",
    ] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    println!("cargo:rerun-if-changed=src");
}

/// The libtorch version tch links against, found the way torch-sys finds it.
fn torch_version() -> String {
    if let Ok(dir) = std::env::var("LIBTORCH") {
        if let Ok(v) = std::fs::read_to_string(Path::new(&dir).join("build-version")) {
            return v.trim().to_string();
        }
    }
    if std::env::var("LIBTORCH_USE_PYTORCH").is_ok() {
        let python = std::env::var("PYTHON_SYS_EXECUTABLE").unwrap_or_else(|_| "python3".into());
        if let Ok(out) = Command::new(python)
            .args(["-c", "import torch; print(torch.__version__)"])
            .output()
        {
            if out.status.success() {
                return String::from_utf8_lossy(&out.stdout).trim().to_string();
            }
        }
    }
    "unknown".into()
}
