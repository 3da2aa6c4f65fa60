//! `vadf sim`: the embedded simulator's tools.
use std::path::{Path, PathBuf};

use vadf_api::Result;

/// `vadf sim` subcommands.
#[derive(clap::Subcommand)]
pub enum Command {
    /// Write scripted-expert demonstrations as a Diffusion Policy replay buffer (zarr v2).
    Demos {
        /// Task: pick-place or push.
        #[arg(long, default_value = "pick-place")]
        task: String,
        /// Successful episodes to write.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Seed of the first episode (then +1 each).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also render one RGB frame per step (data/img).
        #[arg(long)]
        frames: bool,
        /// Frame size in pixels (square).
        #[arg(long, default_value_t = 96)]
        image_size: u32,
        /// Output zarr directory.
        #[arg(long)]
        out: PathBuf,
    },
}

/// Runs the subcommand.
pub fn run(c: Command) -> Result<()> {
    match c {
        Command::Demos {
            task,
            episodes,
            seed,
            frames,
            image_size,
            out,
        } => sim_demos(&task, episodes, seed, frames, image_size, &out),
    }
}

fn sim_demos(
    task: &str,
    episodes: usize,
    seed: u64,
    frames: bool,
    image_size: u32,
    out: &Path,
) -> Result<()> {
    let task: vadf_sim::TaskKind = task.parse()?;
    let mut opts = vadf_sim::DemoOptions::new(task, episodes, seed);
    opts.with_frames = frames;
    opts.sim.image_size = vadf_sim::ImageSize {
        height: image_size,
        width: image_size,
    };
    let demos = vadf_sim::generate_demos(&opts)?;
    vadf_data::write_replay_zarr(&demos.buffer, out, &vadf_data::ReplayKeys::default())?;
    println!(
        "wrote {} episodes ({} steps, state {} / action {}{}) to {}",
        demos.buffer.n_episodes(),
        demos.buffer.len(),
        demos.buffer.state_dim,
        demos.buffer.action_dim,
        if frames {
            format!(", frames {image_size}x{image_size}")
        } else {
            String::new()
        },
        out.display()
    );
    Ok(())
}
