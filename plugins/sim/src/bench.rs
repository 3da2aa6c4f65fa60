//! Throughput measurement (a benchmark, not a test: nothing asserts on time).
use std::time::Instant;

use crate::demos::expert_episode;
use crate::env::{SimConfig, SimEnv};
use crate::task::TaskKind;
use crate::SimError;

/// Measured throughput of one task.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchReport {
    /// Task measured.
    pub task: TaskKind,
    /// Control steps run (expert policy, physics included, no rendering).
    pub control_steps: usize,
    /// Control steps per second on one core.
    pub steps_per_sec: f64,
    /// Frames rendered.
    pub frames: usize,
    /// Frames per second at the configured size.
    pub frames_per_sec: f64,
}

/// Runs expert episodes of `task` until at least `control_steps` steps, then
/// renders `frames` frames at `cfg`'s size, and reports the rates.
pub fn benchmark(
    cfg: &SimConfig,
    control_steps: usize,
    frames: usize,
) -> Result<BenchReport, SimError> {
    let mut env = SimEnv::new(cfg.clone(), 0)?;
    let t0 = Instant::now();
    let mut steps = 0;
    let mut seed = 0;
    while steps < control_steps {
        steps += expert_episode(&mut env, seed, false)?.actions.len();
        seed += 1;
    }
    let dt = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let mut checksum = 0u64;
    for _ in 0..frames {
        checksum += env.render().data[0] as u64;
    }
    std::hint::black_box(checksum);
    let df = t1.elapsed().as_secs_f64();
    Ok(BenchReport {
        task: cfg.task,
        control_steps: steps,
        steps_per_sec: steps as f64 / dt.max(1e-9),
        frames,
        frames_per_sec: frames as f64 / df.max(1e-9),
    })
}
