//! `vadf train`: train a config's backbone (ALN when the config says so),
//! then plot the run. A run directory that already holds files is refused
//! unless `--resume` (continue it) or `--force` (start it over) says which.
use std::path::{Path, PathBuf};

use vadf_api::{Result, VadfError};
use vadf_runtime::trainer::{outputs, TrainSummary};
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
    /// Continue from this checkpoint directory (the run directory may hold
    /// the run being continued).
    #[arg(long, conflicts_with = "force")]
    resume: Option<PathBuf>,
    /// Train from scratch into a run directory that holds a previous run,
    /// deleting its outputs (metrics, summary, checkpoints, plots) first.
    #[arg(long)]
    force: bool,
    /// Train once per seed (comma-separated) into <run_dir>/seed-<s>.
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// Train data parallel as this many local processes (what
    /// `torchrun --nproc-per-node N --no-python vadf train` does; the global
    /// batch `train.batch_size` is split between them).
    #[arg(long, default_value_t = 1)]
    nproc: usize,
    /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
    #[command(flatten)]
    plugins: super::ConfigArgs,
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

/// Deletes what a run writes into `dir` (`--force`); other files stay.
fn remove_outputs(dir: &Path) -> Result<()> {
    let events = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(vadf_runtime::tensorboard::FILE_PREFIX))
                .collect::<Vec<_>>()
        })
        .unwrap_or_default();
    let names = outputs::ALL
        .iter()
        .chain(&plots::TRAIN_PLOTS)
        .map(|s| s.to_string());
    for name in names.chain(events) {
        let p = dir.join(&name);
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        match r {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(VadfError::io(p, e)),
            _ => {}
        }
    }
    Ok(())
}

/// Refuses a run directory that already holds files, unless resuming; with
/// `force`, deletes a previous run's outputs first.
fn prepare_run_dir(dir: &Path, resuming: bool, force: bool) -> Result<()> {
    if resuming {
        return Ok(());
    }
    if force {
        return remove_outputs(dir);
    }
    let mut held: Vec<String> = match std::fs::read_dir(dir) {
        Ok(entries) => entries
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(VadfError::io(dir, e)),
    };
    if held.is_empty() {
        return Ok(());
    }
    held.sort();
    if held.len() > 6 {
        held.truncate(5);
        held.push("...".into());
    }
    Err(VadfError::invalid(
        "run directory",
        format!(
            "{} is not empty (it holds {}); pass --resume <checkpoint> to continue that run \
             (e.g. --resume {}), or --force to delete its outputs and train from scratch, \
             or choose another --run-dir",
            dir.display(),
            held.join(", "),
            dir.join(outputs::CHECKPOINTS).join("last").display()
        ),
    ))
}

/// Trains once, or once per seed.
pub fn run(a: Args) -> Result<()> {
    let comp = a.plugins.compose(&a.config)?;
    let dir = a
        .run_dir
        .unwrap_or_else(|| PathBuf::from("runs").join(&comp.config.name));
    let dirs: Vec<PathBuf> = if a.seeds.is_empty() {
        vec![dir.clone()]
    } else {
        a.seeds
            .iter()
            .map(|s| dir.join(format!("seed-{s}")))
            .collect()
    };
    let (rank, world) = train::launcher_rank()?;
    if a.nproc == 0 || (world > 1 && a.nproc > 1 && a.nproc != world) {
        return Err(VadfError::invalid(
            "--nproc",
            format!(
                "{} with WORLD_SIZE={world}: give at least 1, and leave it out under torchrun",
                a.nproc
            ),
        ));
    }
    if a.nproc > 1 && world == 1 {
        if !a.seeds.is_empty() {
            return Err(VadfError::invalid(
                "--seeds",
                "not with --nproc: run one per seed",
            ));
        }
        return super::launch::local_ranks(a.nproc);
    }
    if world > 1 && !a.seeds.is_empty() {
        return Err(VadfError::invalid(
            "--seeds",
            format!("not under torchrun ({world} ranks): launch one torchrun per seed"),
        ));
    }
    if rank != 0 {
        // Rank 0 prepares the run directory, writes it, plots and reports.
        train::train(&comp, &dir, a.resume)?;
        return Ok(());
    }
    for d in &dirs {
        prepare_run_dir(d, a.resume.is_some(), a.force)?;
    }
    if a.seeds.is_empty() {
        let s = train_and_plot(&comp, &dir, a.resume)?;
        println!(
            "trained {} steps: loss {:.5}, val {} -> {}",
            s.steps,
            s.final_loss,
            val(s.final_val_loss),
            dir.display()
        );
        print_label_weights(&s);
        return Ok(());
    }
    for (seed, d) in a.seeds.into_iter().zip(dirs) {
        let mut c = a.plugins.compose(&a.config)?;
        c.config.seed = seed;
        let s = train_and_plot(&c, &d, a.resume.clone())?;
        println!(
            "seed {seed}: loss {:.5}, val {} -> {}",
            s.final_loss,
            val(s.final_val_loss),
            d.display()
        );
        print_label_weights(&s);
    }
    Ok(())
}

/// The mean trajectory weight per dataset label, when the data has labels.
fn print_label_weights(s: &TrainSummary) {
    let groups = s.weights_by_label();
    if !groups.is_empty() {
        let parts: Vec<String> = groups
            .iter()
            .map(|g| format!("{} {:.3} ({} episodes)", g.label, g.mean(), g.weights.len()))
            .collect();
        println!("  mean trajectory weight by label: {}", parts.join(", "));
    }
}
