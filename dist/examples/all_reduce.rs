//! Times the gradient all-reduce of a data-parallel step on two ranks of
//! this machine (loopback, Gloo): `P` f32 values (default DP-C Push-T's
//! 65.8M parameters) in the trainer's buckets, averaged, `ITERS` times.
//!
//! ```text
//! cargo run -p vadf-dist --example all_reduce -- [P] [ITERS]
//! ```
//! The process is rank 0 and starts itself again as rank 1.
use std::process::Command;
use std::time::{Duration, Instant};

use tch::{Kind, Tensor};
use vadf_dist::{ProcessGroup, ReduceOp, Rendezvous};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let params: i64 = args
        .get(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(65_800_000);
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let (rank, port) = match std::env::var("VADF_BENCH_PORT") {
        Ok(p) => (1, p.parse().expect("port")),
        Err(_) => (
            0,
            vadf_dist::free_loopback_port().expect("a free loopback port"),
        ),
    };
    let child = (rank == 0).then(|| {
        Command::new(std::env::current_exe().unwrap())
            .args(&args[1..])
            .env("VADF_BENCH_PORT", port.to_string())
            .spawn()
            .unwrap()
    });
    tch::set_num_threads(1);
    let pg = ProcessGroup::new(&Rendezvous::loopback(
        rank,
        2,
        port,
        Duration::from_secs(120),
    ))
    .expect("join");
    // A U-Net's gradients: many tensors, a few large ones.
    let sizes = [params / 2, params / 4, params / 8, params / 16];
    let rest = params - sizes.iter().sum::<i64>();
    let mut grads: Vec<Tensor> = sizes
        .iter()
        .chain(std::iter::once(&rest))
        .map(|&n| Tensor::ones([n], (Kind::Float, tch::Device::Cpu)))
        .collect();
    pg.all_reduce(&mut grads, ReduceOp::Avg).expect("warm-up");
    let mut ms = Vec::with_capacity(iters);
    for _ in 0..iters {
        pg.barrier().expect("barrier");
        let t0 = Instant::now();
        pg.all_reduce(&mut grads, ReduceOp::Avg)
            .expect("all_reduce");
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    if rank == 0 {
        ms.sort_by(f64::total_cmp);
        let med = ms[ms.len() / 2];
        println!(
            "all_reduce of {params} f32 ({:.1} MB) over 2 ranks, Gloo on loopback: median {med:.1} ms of {iters} (min {:.1}, max {:.1}); {:.2} GB/s of gradient",
            params as f64 * 4e-6,
            ms[0],
            ms[ms.len() - 1],
            params as f64 * 4.0 / (med * 1e6),
        );
        assert!(child.unwrap().wait().unwrap().success());
    }
}
