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
        /// Also render one RGB frame per step (data/img, as DP's image Push-T).
        #[arg(long, alias = "images")]
        frames: bool,
        /// Frame size in pixels (square).
        #[arg(long, default_value_t = 96)]
        image_size: u32,
        /// Also sample one point cloud of this many points per step
        /// (data/point_cloud, DP3's layout).
        #[arg(long)]
        points: Option<usize>,
        /// Output zarr directory.
        #[arg(long)]
        out: PathBuf,
    },
}

/// Runs the subcommand.
pub fn run(c: Command) -> Result<()> {
    let Command::Demos {
        task,
        episodes,
        seed,
        frames,
        image_size,
        points,
        out,
    } = c;
    let task: vadf_sim::TaskKind = task.parse()?;
    let mut opts = vadf_sim::DemoOptions::new(task, episodes, seed);
    opts.with_frames = frames;
    opts.sim.image_size = vadf_sim::ImageSize {
        height: image_size,
        width: image_size,
    };
    opts.sim.obs_points = points;
    opts.sim.check()?;
    sim_demos(&opts, &out)
}

fn sim_demos(opts: &vadf_sim::DemoOptions, out: &Path) -> Result<()> {
    let demos = vadf_sim::generate_demos(opts)?;
    vadf_data::write_replay_zarr(&demos.buffer, out, &vadf_data::ReplayKeys::default())?;
    let mut extra = String::new();
    if opts.with_frames {
        let s = opts.sim.image_size;
        extra.push_str(&format!(", frames {}x{}", s.height, s.width));
    }
    if let Some(n) = opts.sim.obs_points {
        extra.push_str(&format!(", point clouds of {n}"));
    }
    println!(
        "wrote {} episodes ({} steps, state {} / action {}{extra}) to {}",
        demos.buffer.n_episodes(),
        demos.buffer.len(),
        demos.buffer.state_dim,
        demos.buffer.action_dim,
        out.display()
    );
    Ok(())
}
