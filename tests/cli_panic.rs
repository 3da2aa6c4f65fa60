//! A panic never reaches the user as a Rust panic: `vadf` prints one
//! `error:` line and exits 1 (not 101); `VADF_LOG=debug` adds where it
//! happened and a backtrace. The panic is the binary's test-only trigger
//! (`VADF_TEST_PANIC`): no input is meant to reach one.
use std::process::Command;

fn vadf_panicking(log: Option<&str>) -> (Option<i32>, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_vadf"));
    c.arg("plugins").env("VADF_TEST_PANIC", "1");
    match log {
        Some(l) => c.env("VADF_LOG", l),
        None => c.env_remove("VADF_LOG"),
    };
    let out = c.output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_panic_is_one_error_line_and_exit_status_1() {
    let (code, stderr) = vadf_panicking(None);
    assert_eq!(code, Some(1), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.starts_with("error: internal error") && stderr.contains("VADF_TEST_PANIC is set"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("panicked at") && !stderr.contains("RUST_BACKTRACE"),
        "{stderr}"
    );
}

#[test]
fn vadf_log_debug_adds_the_location_and_a_backtrace() {
    let (code, stderr) = vadf_panicking(Some("debug"));
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("src/main.rs:"), "location: {stderr}");
    assert!(stderr.contains("main"), "backtrace: {stderr}");
    let last = stderr.lines().last().unwrap_or_default();
    assert!(last.starts_with("error: internal error"), "{stderr}");
}
