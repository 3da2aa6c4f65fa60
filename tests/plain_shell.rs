//! The `vadf` binary starts from a plain shell: no `LD_LIBRARY_PATH`, no
//! virtualenv, nothing from scripts/env.sh (libtorch is found through the
//! rpath build.rs records).
#[test]
fn vadf_runs_without_the_project_environment() {
    let home = std::env::var_os("HOME").unwrap_or_else(|| "/tmp".into());
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vadf"))
        .arg("plugins")
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .env("HOME", home)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "vadf plugins failed from a plain shell: {err}"
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("dp-unet") && text.contains("hvts"), "{text}");
}
