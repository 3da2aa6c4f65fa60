//! Data-parallel training on two real ranks (c10d Gloo on loopback): the
//! test process is rank 0 and starts itself again as rank 1 (same test,
//! `VADF_DP_RANK=1`). Global batch B on 2 ranks takes the steps one process
//! with batch B takes: the same losses, the same π(k) and episode weights on
//! every rank; a 2-rank checkpoint resumes on 1 rank; a dead rank fails the
//! other with a clear error.
mod train_support;

use std::process::{Child, Command};
use std::time::Duration;

use train_support::*;
use vadf_dist::{ProcessGroup, Rendezvous};
use vadf_runtime::trainer::{train, train_in, TrainOptions, TrainSummary};

const RANK: &str = "VADF_DP_RANK";
const PORT: &str = "VADF_DP_PORT";
const DIR: &str = "VADF_DP_DIR";

fn free_port() -> u16 {
    vadf_dist::free_loopback_port().unwrap()
}

fn group(rank: usize, port: u16) -> ProcessGroup {
    ProcessGroup::new(&Rendezvous::loopback(
        rank,
        2,
        port,
        Duration::from_secs(60),
    ))
    .unwrap()
}

/// `Some((port, dir))` in the rank-1 child.
fn child() -> Option<(u16, std::path::PathBuf)> {
    std::env::var(RANK).ok()?;
    Some((
        std::env::var(PORT).ok()?.parse().ok()?,
        std::env::var(DIR).ok()?.into(),
    ))
}

fn spawn_rank_1(test: &str, port: u16, dir: &std::path::Path) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", test, "--nocapture", "--test-threads=1"])
        .env(RANK, "1")
        .env(PORT, port.to_string())
        .env(DIR, dir)
        .spawn()
        .unwrap()
}

/// Batch 16, no validation (rank 0 validates alone), a checkpoint every 4 steps.
fn dp_opts(steps: usize) -> TrainOptions {
    TrainOptions {
        batch_size: 16,
        val_ratio: 0.0,
        checkpoint_every: 4,
        ..opts(steps)
    }
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + x.abs()),
            "{what}[{i}]: {x} vs {y}"
        );
    }
}

/// The one-process run, then this rank's share of the 2-rank run: same steps.
fn matches_one_process(rank: usize, port: u16, dir: &std::path::Path) -> TrainSummary {
    tch::set_num_threads(1);
    let (one, _) = train(
        aln_parts(32, 1),
        dp_opts(8),
        run_spec(&dir.join(format!("one-{rank}")), None),
    )
    .unwrap();
    let (two, parts) = train_in(
        aln_parts(32, 1 + rank as i64), // other init on rank 1: rank 0's weights are broadcast
        dp_opts(8),
        run_spec(&dir.join("two"), None),
        Some(group(rank, port)),
    )
    .unwrap();
    assert_eq!(two.world_size, 2);
    close(&one.losses, &two.losses, 1e-5, "per-step loss");
    close(
        &one.pi_history.last().unwrap().1,
        &parts.timestep_sampler.distribution(),
        1e-5,
        "π(k) at the end",
    );
    close(
        &one.trajectory_weights,
        &two.trajectory_weights,
        1e-5,
        "episode weights",
    );
    two
}

#[test]
fn two_ranks_take_the_steps_of_one_process_with_the_global_batch() {
    const NAME: &str = "two_ranks_take_the_steps_of_one_process_with_the_global_batch";
    if let Some((port, dir)) = child() {
        let s = matches_one_process(1, port, &dir);
        assert!(s.last_checkpoint.is_none(), "rank 1 writes no checkpoint");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut rank1 = spawn_rank_1(NAME, port, tmp.path());
    let two = matches_one_process(0, port, tmp.path());
    assert!(rank1.wait().unwrap().success(), "rank 1 failed");
    // Rank 0 alone wrote the run: its metrics, summary and checkpoint.
    let run = tmp.path().join("two");
    assert!(run.join("metrics.jsonl").is_file() && run.join("summary.json").is_file());
    assert!(run.join("checkpoints/last/model.safetensors").is_file());
    // The 2-rank checkpoint of step 4 resumes on one rank: steps 5..8 as the 2-rank run took them.
    let (more, _) = train(
        aln_parts(32, 7),
        dp_opts(8),
        run_spec(
            &tmp.path().join("resumed"),
            Some(run.join("checkpoints/step_00000004")),
        ),
    )
    .unwrap();
    close(
        &two.losses[4..],
        &more.losses,
        1e-5,
        "loss after resuming on 1 rank",
    );
}

#[test]
fn a_dead_rank_fails_training_with_the_rank_and_the_cause() {
    const NAME: &str = "a_dead_rank_fails_training_with_the_rank_and_the_cause";
    if let Some((port, _)) = child() {
        let g = group(1, port);
        g.barrier().unwrap();
        std::process::exit(3); // dies before the first step, without a goodbye
    }
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut rank1 = spawn_rank_1(NAME, port, tmp.path());
    let g = group(0, port);
    g.barrier().unwrap();
    assert_eq!(rank1.wait().unwrap().code(), Some(3));
    let t0 = std::time::Instant::now();
    let e = match train_in(
        aln_parts(16, 1),
        dp_opts(4),
        run_spec(tmp.path(), None),
        Some(g),
    ) {
        Ok(_) => panic!("trained with a dead rank"),
        Err(e) => e.to_string(),
    };
    assert!(t0.elapsed() < Duration::from_secs(60), "{:?}", t0.elapsed());
    assert!(e.contains("rank 0 of 2"), "{e}");
}
