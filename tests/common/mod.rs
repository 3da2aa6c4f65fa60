//! Helpers shared by the integration tests.
#![allow(dead_code, unused_macros)]
use std::path::{Path, PathBuf};
use std::process::Command;

/// The tables of a tiny DP-C on four pick-place demos from the sim's
/// expert (`[policy]`, `[backbone]`, `[noise]`, `[dataset]`), for
/// `concat!` into a test's config (`#[macro_use] mod common;`).
macro_rules! tiny_dpc_tables {
    () => {
        r#"
[policy]
state_dim = 8
action_dim = 3
horizon = 16
n_obs_steps = 2
n_action_steps = 8

[backbone]
kind = "dp-unet"
diffusion_step_embed_dim = 8
down_dims = [8, 16]
kernel_size = 3
n_groups = 4

[noise]
kind = "ddpm"
num_train_timesteps = 20

[dataset]
kind = "sim-expert"
task = "pick-place"
episodes = 4
seed = 0
"#
    };
}

/// ALN's two samplers at the tiny DP-C's size, for `concat!` after `[train]`.

macro_rules! tiny_aln_samplers {
    () => {
        r#"
[train.timestep_sampler]
kind = "aln"
num_train_timesteps = 20
embed_dim = 8
hidden = 16
warmup_steps = 2

[train.episode_sampler]
kind = "aln-reweight"
"#
    };
}

/// Repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Builds a cdylib crate with cargo (same toolchain and target dir as the
/// tests) and returns the path of the library it produced.
pub fn build_cdylib(manifest: &Path, features: &[&str], envs: &[(&str, &str)]) -> PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args([
        "build",
        "--quiet",
        "--message-format=json",
        "--manifest-path",
    ])
    .arg(manifest);
    if !features.is_empty() {
        cmd.arg("--features").arg(features.join(","));
    }
    for (k, _) in std::env::vars().filter(|(k, _)| k.starts_with("TAMPER_")) {
        cmd.env_remove(k);
    }
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run cargo");
    assert!(
        out.status.success(),
        "building {} failed:\n{}",
        manifest.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    for line in stdout.lines() {
        let Ok(msg) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if msg["reason"] == "compiler-artifact"
            && msg["target"]["kind"]
                .as_array()
                .is_some_and(|k| k.iter().any(|x| x == "cdylib"))
        {
            if let Some(f) = msg["filenames"]
                .as_array()
                .and_then(|f| f.iter().find_map(|x| x.as_str()))
            {
                return PathBuf::from(f);
            }
        }
    }
    panic!(
        "no cdylib artifact in cargo's output for {}",
        manifest.display()
    );
}

/// The example MLP denoiser plugin, built once per test process.
pub fn example_plugin() -> PathBuf {
    static LIB: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    LIB.get_or_init(|| {
        build_cdylib(
            &root().join("examples/plugin-mlp-denoiser/Cargo.toml"),
            &[],
            &[],
        )
    })
    .clone()
}
