//! Two real ranks on loopback: the test process is rank 0 and starts itself
//! again as rank 1 (same test, `VADF_DIST_RANK=1`), both joining through
//! c10d's TCPStore and Gloo exactly as torchrun-launched processes do.
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use tch::{Kind, Tensor};
use vadf_dist::{DistError, ProcessGroup, ReduceOp, Rendezvous};

const CHILD: &str = "VADF_DIST_RANK";
const PORT: &str = "VADF_DIST_PORT";

fn free_port() -> u16 {
    vadf_dist::free_loopback_port().unwrap()
}

fn rendezvous(rank: usize, port: u16, timeout: Duration) -> Rendezvous {
    Rendezvous::loopback(rank, 2, port, timeout)
}

/// This process's role: `Some((rank 1, port))` in the child.
fn child_role() -> Option<u16> {
    std::env::var(CHILD).ok()?;
    std::env::var(PORT).ok()?.parse().ok()
}

/// Starts rank 1: this test binary running only `test`.
fn spawn_rank_1(test: &str, port: u16) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", test, "--nocapture", "--test-threads=1"])
        .env(CHILD, "1")
        .env(PORT, port.to_string())
        .spawn()
        .unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).reshape([-1])).unwrap()
}

/// What both ranks run; rank r's inputs are built from r so each result is known.
fn collectives(pg: &ProcessGroup) {
    let r = pg.rank() as f64;
    // Three tensors, one non-contiguous, over buckets of 16 bytes: several flat buffers.
    let mut ts = vec![
        Tensor::from_slice(&[1.0f32, 2.0]) * (r + 1.0),
        Tensor::from_slice(&[10.0f32, 20.0, 30.0, 40.0])
            .reshape([2, 2])
            .transpose(0, 1)
            * (r + 1.0),
        Tensor::from_slice(&[r as f32]),
    ];
    pg.all_reduce(&mut ts, ReduceOp::Sum).unwrap();
    assert_eq!(values(&ts[0]), [3.0, 6.0]);
    assert_eq!(values(&ts[1]), [30.0, 90.0, 60.0, 120.0]);
    assert_eq!(values(&ts[2]), [1.0]);
    let mut avg = vec![Tensor::from_slice(&[2.0f64 * (r + 1.0)])];
    pg.all_reduce(&mut avg, ReduceOp::Avg).unwrap();
    assert_eq!(values(&avg[0]), [3.0]);
    let mut ints = vec![Tensor::from_slice(&[1i64])];
    let e = pg.all_reduce(&mut ints, ReduceOp::Avg).unwrap_err();
    assert!(matches!(e, DistError::BadTensors { .. }), "{e}");
    let mut b = vec![Tensor::from_slice(&[r as f32 + 5.0; 3])];
    pg.broadcast(&mut b, 1).unwrap();
    assert_eq!(values(&b[0]), [6.0; 3]);
    pg.barrier().unwrap();
    let g = pg
        .all_gather(&Tensor::from_slice(&[r as f32, 7.0]))
        .unwrap();
    assert_eq!(
        g.iter().map(values).collect::<Vec<_>>(),
        [vec![0.0, 7.0], vec![1.0, 7.0]]
    );
    // Each rank's per-sample losses, joined in rank order (the trainer's use).
    let mine = Tensor::from_slice(&[0.0f32, 1.0, 2.0]) + 10.0 * r;
    let joined = Tensor::cat(&pg.all_gather(&mine).unwrap(), 0);
    assert_eq!(values(&joined), [0.0, 1.0, 2.0, 10.0, 11.0, 12.0]);
    // An undefined tensor (a parameter without a gradient) is named before c10d sees it.
    let e = pg
        .all_reduce(&mut [Tensor::new()], ReduceOp::Sum)
        .unwrap_err();
    assert!(e.to_string().contains("undefined"), "{e}");
}

#[test]
fn two_ranks_reduce_broadcast_and_gather() {
    const NAME: &str = "two_ranks_reduce_broadcast_and_gather";
    let timeout = Duration::from_secs(60);
    if let Some(port) = child_role() {
        let pg = ProcessGroup::new(&rendezvous(1, port, timeout))
            .unwrap()
            .with_bucket_bytes(16);
        collectives(&pg);
        return;
    }
    let port = free_port();
    let mut child = spawn_rank_1(NAME, port);
    let pg = ProcessGroup::new(&rendezvous(0, port, timeout))
        .unwrap()
        .with_bucket_bytes(16);
    assert_eq!((pg.rank(), pg.world_size()), (0, 2));
    collectives(&pg);
    assert!(child.wait().unwrap().success(), "rank 1 failed");
}

#[test]
fn a_dead_rank_fails_the_others_collective_with_a_clear_error() {
    const NAME: &str = "a_dead_rank_fails_the_others_collective_with_a_clear_error";
    let timeout = Duration::from_secs(20);
    if let Some(port) = child_role() {
        let pg = ProcessGroup::new(&rendezvous(1, port, timeout)).unwrap();
        pg.barrier().unwrap();
        // Dies mid-run, as a killed rank would: no goodbye to the group.
        std::process::exit(3);
    }
    let port = free_port();
    let mut child = spawn_rank_1(NAME, port);
    let pg = ProcessGroup::new(&rendezvous(0, port, timeout)).unwrap();
    pg.barrier().unwrap();
    assert_eq!(child.wait().unwrap().code(), Some(3));
    let t0 = Instant::now();
    let mut ts = vec![Tensor::ones([4], (Kind::Float, tch::Device::Cpu))];
    let e = pg.all_reduce(&mut ts, ReduceOp::Sum).unwrap_err();
    assert!(
        t0.elapsed() < timeout + Duration::from_secs(5),
        "{:?}",
        t0.elapsed()
    );
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            DistError::Collective {
                rank: 0,
                world: 2,
                ..
            }
        ) && msg.contains("all_reduce on rank 0 of 2"),
        "{msg}"
    );
}

#[test]
fn a_missing_rank_times_out_the_rendezvous() {
    let port = free_port();
    let t0 = Instant::now();
    let e = ProcessGroup::new(&rendezvous(0, port, Duration::from_millis(1500)))
        .err()
        .expect("rank 1 never comes");
    assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", t0.elapsed());
    let msg = e.to_string();
    assert!(
        msg.contains("rank 0 of 2")
            && msg.contains(&format!("127.0.0.1:{port}"))
            && msg.contains("1500 ms"),
        "{msg}"
    );
}
