//! `vadf train`: train a config's backbone (ALN when the config says so),
//! then plot the run.
use std::path::{Path, PathBuf};

use vadf_api::Result;
use vadf_runtime::trainer::TrainSummary;
use vadf_runtime::{train, Composition};

use crate::report::plots;

/// Arguments of `vadf train`.
#[derive(clap::Args)]
pub struct Args {
    /// The TOML config.
    config: PathBuf,
    /// Run directory (default: runs/<name>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue from this checkpoint directory.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Train once per seed (comma-separated) into <run_dir>/seed-<s>.
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// `--allow-plugin PATH`: the plugin libraries it may load.
    #[command(flatten)]
    plugins: super::AllowPlugins,
}

/// Trains `comp` into `dir` and writes the training plots there (a plot
/// that cannot be written is a warning: it never costs a finished run).
pub fn train_and_plot(
    comp: &Composition,
    dir: &Path,
    resume: Option<PathBuf>,
) -> Result<TrainSummary> {
    let s = train::train(comp, dir, resume)?;
    if let Err(e) = plots::write_plots(dir, &s) {
        tracing::warn!(error = %e, "could not write the training plots");
    }
    Ok(s)
}

fn val(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.5}"))
        .unwrap_or_else(|| "none (no held-out episodes)".into())
}

/// Trains once, or once per seed.
pub fn run(a: Args) -> Result<()> {
    let comp = a.plugins.compose(&a.config)?;
    let dir = a
        .run_dir
        .unwrap_or_else(|| PathBuf::from("runs").join(&comp.config.name));
    if a.seeds.is_empty() {
        let s = train_and_plot(&comp, &dir, a.resume)?;
        println!(
            "trained {} steps: loss {:.5}, val {} -> {}",
            s.steps,
            s.final_loss,
            val(s.final_val_loss),
            dir.display()
        );
        return Ok(());
    }
    for seed in a.seeds {
        let mut c = a.plugins.compose(&a.config)?;
        c.config.seed = seed;
        let d = dir.join(format!("seed-{seed}"));
        let s = train_and_plot(&c, &d, a.resume.clone())?;
        println!(
            "seed {seed}: loss {:.5}, val {} -> {}",
            s.final_loss,
            val(s.final_val_loss),
            d.display()
        );
    }
    Ok(())
}
