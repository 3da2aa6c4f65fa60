//! Config composition: every kind of bad input is an error naming the file,
//! the key path and the valid choices; `vadf validate` exits non-zero on it.
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use vadf::Composition;

const POLICY: &str =
    "[policy]\nstate_dim = 3\naction_dim = 2\nhorizon = 8\nn_obs_steps = 2\nn_action_steps = 4\n";

fn config(dir: &Path, body: &str) -> PathBuf {
    let lib = common::example_plugin();
    let file = dir.join("run.toml");
    std::fs::write(
        &file,
        format!("[plugins]\nload = [\"{}\"]\n{body}", lib.display()),
    )
    .unwrap();
    file
}

/// The config with its plugin library allowed and loaded (what `vadf train
/// --allow-plugin LIB` composes).
fn composed(file: &Path) -> vadf_runtime::Result<Composition> {
    let mut comp = Composition::load(file)?;
    let mut allow = vadf_runtime::AllowList::none();
    allow.allow(&common::example_plugin())?;
    comp.load_plugins(&allow)?;
    Ok(comp)
}

fn error_of(dir: &Path, body: &str) -> String {
    let file = config(dir, body);
    let r = composed(&file).and_then(|c| c.validate());
    let msg = r.err().expect("config should be rejected").to_string();
    assert!(
        msg.contains(file.to_str().unwrap()),
        "message names the file: {msg}"
    );
    msg
}

#[test]
fn valid_config_validates() {
    let dir = tempfile::tempdir().unwrap();
    let file = config(
        dir.path(),
        &format!("{POLICY}[backbone]\nkind = \"mlp-denoiser\"\nhidden = 32\n"),
    );
    let checked = composed(&file).unwrap().validate().unwrap();
    assert_eq!(
        checked,
        vec!["backbone: denoiser `mlp-denoiser`".to_string()]
    );
}

#[test]
fn unknown_kind_names_the_valid_kinds() {
    let dir = tempfile::tempdir().unwrap();
    let msg = error_of(
        dir.path(),
        &format!("{POLICY}[backbone]\nkind = \"mlp-denoisr\"\n"),
    );
    assert!(msg.contains("`backbone.kind`"), "{msg}");
    assert!(
        msg.contains("unknown denoiser plugin `mlp-denoisr`"),
        "{msg}"
    );
    assert!(
        msg.contains("valid choices:") && msg.contains("mlp-denoiser"),
        "{msg}"
    );
}

#[test]
fn unknown_key_names_the_path_and_valid_keys() {
    let dir = tempfile::tempdir().unwrap();
    let msg = error_of(
        dir.path(),
        &format!("{POLICY}[backbone]\nkind = \"mlp-denoiser\"\nhiden = 32\n"),
    );
    assert!(msg.contains("`backbone.hiden`"), "{msg}");
    assert!(
        msg.contains("unknown field `hiden`") && msg.contains("`hidden`"),
        "{msg}"
    );

    let msg = error_of(dir.path(), &format!("{POLICY}[polcy]\nx = 1\n"));
    assert!(
        msg.contains("unknown field `polcy`") && msg.contains("`policy`"),
        "{msg}"
    );
}

#[test]
fn wrong_type_names_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let msg = error_of(
        dir.path(),
        &format!("{POLICY}[backbone]\nkind = \"mlp-denoiser\"\nhidden = \"wide\"\n"),
    );
    assert!(
        msg.contains("`backbone.hidden`") && msg.contains("invalid type"),
        "{msg}"
    );

    let msg = error_of(dir.path(), "[policy]\nstate_dim = \"three\"\naction_dim = 2\nhorizon = 8\nn_obs_steps = 2\nn_action_steps = 4\n");
    assert!(msg.contains("`policy.state_dim`"), "{msg}");
}

#[test]
fn out_of_range_names_the_range() {
    let dir = tempfile::tempdir().unwrap();
    let msg = error_of(
        dir.path(),
        &format!("{POLICY}[backbone]\nkind = \"mlp-denoiser\"\nhidden = 0\n"),
    );
    assert!(
        msg.contains("`backbone.hidden`") && msg.contains("valid: 1 ..="),
        "{msg}"
    );

    // n_action_steps can never exceed horizon - n_obs_steps + 1 = 7.
    let msg = error_of(dir.path(), "[policy]\nstate_dim = 3\naction_dim = 2\nhorizon = 8\nn_obs_steps = 2\nn_action_steps = 8\n");
    assert!(
        msg.contains("`policy.n_action_steps`") && msg.contains("= 7"),
        "{msg}"
    );
}

#[test]
fn scheduler_action_ranges_are_checked_against_the_policy() {
    let dir = tempfile::tempdir().unwrap();
    let msg = error_of(
        dir.path(),
        &format!("{POLICY}[scheduler]\nkind = \"anything\"\n[scheduler.ranges]\nn_action_steps = [4, 9]\n"),
    );
    assert!(
        msg.contains("`scheduler.ranges.n_action_steps`") && msg.contains("9 is out of range"),
        "{msg}"
    );
}

#[test]
fn not_toml_says_where() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("bad.toml");
    std::fs::write(&file, "[policy\nstate_dim = 3\n").unwrap();
    let msg = Composition::load(&file).err().unwrap().to_string();
    assert!(msg.contains("not valid TOML (line 1)"), "{msg}");
}

#[test]
fn vadf_validate_exits_nonzero_with_the_message() {
    let dir = tempfile::tempdir().unwrap();
    // No plugin library: every kind must resolve.
    let file = dir.path().join("typo.toml");
    std::fs::write(&file, format!("{POLICY}[noise]\nkind = \"ddpn\"\n")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .arg("validate")
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.starts_with("error: ") && stderr.contains("valid choices"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");

    let good = config(
        dir.path(),
        &format!("{POLICY}[backbone]\nkind = \"mlp-denoiser\"\n"),
    );
    let out = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .arg("validate")
        .arg(&good)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The library is not loaded: its kind is reported as not checked.
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("valid"), "{stdout}");
    assert!(
        stdout.contains("--  plugins: ")
            && stdout.contains("--  backbone: denoiser `mlp-denoiser`"),
        "{stdout}"
    );
}

#[test]
fn vadf_plugins_lists_dynamic_plugins_with_their_library() {
    let lib = common::example_plugin();
    let out = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .arg("plugins")
        .arg("--load")
        .arg(&lib)
        .output()
        .unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let row = stdout
        .lines()
        .find(|l| l.contains("mlp-denoiser"))
        .expect("listed");
    assert!(
        row.starts_with("denoiser") && row.contains(lib.to_str().unwrap()),
        "{row}"
    );
}
