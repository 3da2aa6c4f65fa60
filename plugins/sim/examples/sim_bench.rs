//! Throughput of the simulator: control steps per second (expert policy,
//! physics, no rendering) and frames per second, on one core.
//!
//! `cargo run -p vadf-sim --example sim_bench [-- STEPS FRAMES]`
use vadf_sim::{benchmark, ImageSize, SimConfig, TaskKind};

fn main() -> Result<(), vadf_sim::SimError> {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(200_000);
    let frames: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(2_000);
    println!("| task | control steps/s | frames/s 96x96 | frames/s 256x256 |");
    println!("|---|---:|---:|---:|");
    for task in TaskKind::ALL {
        let small = benchmark(&SimConfig::new(task), steps, frames)?;
        let big = benchmark(
            &SimConfig {
                image_size: ImageSize {
                    height: 256,
                    width: 256,
                },
                ..SimConfig::new(task)
            },
            1,
            frames / 4,
        )?;
        println!(
            "| {task} | {:.0} | {:.0} | {:.0} |",
            small.steps_per_sec, small.frames_per_sec, big.frames_per_sec
        );
    }
    Ok(())
}
