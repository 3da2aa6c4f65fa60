//! The launch line of the README: `torchrun --nproc-per-node 2 --no-python
//! vadf train CONFIG`, torchrun from the project's virtualenv (its agent
//! serves the store; the ranks join it as clients), on loopback. Rank 0
//! writes the run; it trained as 2 ranks with the config's global batch.
#[macro_use]
mod common;

use std::path::PathBuf;
use std::process::Command;

use vadf_runtime::trainer::{MetricsLine, TrainSummary};

const CONFIG: &str = concat!(
    r#"
name = "torchrun-tiny"
seed = 3
device = "cpu"
"#,
    tiny_dpc_tables!(),
    r#"
[train]
steps = 4
batch_size = 8
lr = 1e-3
warmup_steps = 2
val_ratio = 0.25
val_every = 2
log_every = 1
progress = false
dist_timeout_s = 120
"#,
    tiny_aln_samplers!(),
);

fn torchrun() -> PathBuf {
    let venv = std::env::var_os("VIRTUAL_ENV").expect(
        "VIRTUAL_ENV unset: run the tests through scripts/test.sh (it sets up the venv with torch)",
    );
    let t = PathBuf::from(venv).join("bin/torchrun");
    assert!(
        t.is_file(),
        "{} missing: the venv's torch wheel installs it",
        t.display()
    );
    t
}

/// Runs `cmd` (a launcher of `vadf train CFG --run-dir RUN` as 2 ranks) and
/// checks what rank 0 wrote; returns the summary and the metrics lines.
fn two_rank_run(mut cmd: Command, run: &std::path::Path) -> (TrainSummary, Vec<MetricsLine>) {
    let out = cmd
        .env("GLOO_SOCKET_IFNAME", "lo")
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "the launch failed:\n{log}");
    // One report line, from rank 0.
    assert_eq!(log.matches("trained 4 steps").count(), 1, "{log}");
    let s: TrainSummary =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!((s.world_size, s.steps), (2, 4));
    assert!(s.final_val_loss.is_some_and(f64::is_finite));
    let lines: Vec<MetricsLine> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        lines.iter().map(|l| l.step).collect::<Vec<_>>(),
        [1, 2, 3, 4]
    );
    assert!(run.join("checkpoints/last/model.safetensors").is_file());
    (s, lines)
}

#[test]
fn torchrun_and_nproc_launch_vadf_train_as_the_same_two_ranks() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let port = vadf_dist::free_loopback_port().unwrap();
    let by_torchrun = tmp.path().join("torchrun");
    let mut cmd = Command::new(torchrun());
    cmd.args([
        "--nproc-per-node",
        "2",
        "--master-port",
        &port.to_string(),
        "--no-python",
    ])
    .arg(env!("CARGO_BIN_EXE_vadf"))
    .arg("train")
    .arg(&cfg)
    .arg("--run-dir")
    .arg(&by_torchrun);
    let (a, a_lines) = two_rank_run(cmd, &by_torchrun);
    // `vadf train --nproc 2` starts the same two ranks itself: the same run.
    let by_nproc = tmp.path().join("nproc");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vadf"));
    cmd.arg("train")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&by_nproc)
        .args(["--nproc", "2"]);
    let (b, b_lines) = two_rank_run(cmd, &by_nproc);
    assert_eq!(a.losses, b.losses);
    let loss = |l: &[MetricsLine]| l.iter().map(|m| m.loss).collect::<Vec<_>>();
    assert_eq!(loss(&a_lines), loss(&b_lines));
}

#[test]
fn nproc_stops_and_names_a_failing_rank() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("odd.toml");
    // 7 samples cannot be split evenly between 2 ranks: every rank refuses.
    std::fs::write(&cfg, CONFIG.replace("batch_size = 8", "batch_size = 7")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .arg("train")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(tmp.path().join("run"))
        .args(["--nproc", "2"])
        .env("GLOO_SOCKET_IFNAME", "lo")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a multiple of the world size 2"), "{err}");
    assert!(
        err.contains("of 2 exited with") && err.contains("other ranks were stopped"),
        "{err}"
    );
}
