//! Bakes the facts the dynamic-plugin ABI check compares into the crate:
//! rustc version, target triple, libtorch version and a fingerprint of this
//! crate's own source (so two builds of "the same version" with different
//! trait definitions still refuse each other).
use std::path::{Path, PathBuf};
use std::process::Command;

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
    println!(
        "cargo:rustc-env=VADF_API_FINGERPRINT={:016x}",
        fingerprint()
    );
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

/// FNV-1a over the crate's sources, in sorted path order.
fn fingerprint() -> u64 {
    let mut files = Vec::new();
    collect(&PathBuf::from("src"), &mut files);
    files.sort();
    let mut h: u64 = 0xcbf29ce484222325;
    for f in files {
        for b in f
            .to_string_lossy()
            .bytes()
            .chain(std::fs::read(&f).unwrap_or_default())
        {
            h ^= b as u64;
            h = h.wrapping_mul(0x100000001b3);
        }
    }
    h
}

fn collect(dir: &Path, out: &mut Vec<PathBuf>) {
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                collect(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
}
