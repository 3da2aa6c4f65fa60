//! Cost of the ALN sampler per training step (sample + update), CPU.
//!
//! `cargo run --release -p vadf-aln --example aln_overhead -- [threads] [batch] [K]`
use std::time::Instant;

use vadf_aln::{AlnParams, AlnReweight, AlnReweightParams, AlnSampler};
use vadf_api::{rng::seeded, EpisodeSampler, TimestepSampler, TrainProgress};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let threads = args.first().copied().unwrap_or(1);
    let batch = args.get(1).copied().unwrap_or(256);
    let k = args.get(2).copied().unwrap_or(100);
    tch::set_num_threads(threads as i32);
    let mut s = AlnSampler::new(
        AlnParams {
            num_train_timesteps: k,
            warmup_steps: 0,
            ..Default::default()
        },
        0,
    )
    .unwrap();
    let mut ep = AlnReweight::new(AlnReweightParams::default());
    ep.init(&vec![100; 90]).unwrap();
    let mut rng = seeded(0);
    let n = 300;
    let mut times = Vec::with_capacity(n);
    let mut times_ep = Vec::with_capacity(n);
    for step in 0..n {
        let pr = TrainProgress {
            step,
            total_steps: n,
        };
        let t0 = Instant::now();
        let ts = s.sample(batch, &mut rng).unwrap();
        let losses: Vec<f32> = ts.iter().map(|&t| 1.0 + (t as f32 / k as f32)).collect();
        s.update(&ts, &losses, pr).unwrap();
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        let t1 = Instant::now();
        let eps = ep.sample(batch, &mut rng).unwrap();
        ep.update(&eps, &ts, &losses, pr).unwrap();
        times_ep.push(t1.elapsed().as_secs_f64() * 1e3);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    println!(
        "threads {threads} batch {batch} K {k}: aln sample+update median {:.3} ms, aln-reweight {:.3} ms",
        med(&mut times),
        med(&mut times_ep)
    );
}
