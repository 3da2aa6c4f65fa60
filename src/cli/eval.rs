//! `vadf eval`: evaluate checkpoints with every `[eval]` variant and write the report.
use std::path::PathBuf;

use vadf_api::Result;

use crate::report;

/// Arguments of `vadf eval`.
#[derive(clap::Args)]
pub struct Args {
    /// The TOML config.
    config: PathBuf,
    /// Checkpoint directories (one per training seed: tables show mean ± std over them).
    #[arg(long, required = true, num_args = 1..)]
    checkpoint: Vec<PathBuf>,
    /// Episodes per variant (overrides `[eval] episodes`).
    #[arg(long)]
    episodes: Option<usize>,
    /// Where to write eval.json and report.md (default: runs/<name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
    #[command(flatten)]
    plugins: super::ConfigArgs,
}

/// Evaluates and prints the table.
pub fn run(a: Args) -> Result<()> {
    let mut comp = a.plugins.compose(&a.config)?;
    if let Some(n) = a.episodes {
        let eval = comp.config.eval.get_or_insert_with(toml::Table::new);
        eval.insert("episodes".into(), toml::Value::Integer(n as i64));
    }
    let dir = a
        .out
        .unwrap_or_else(|| PathBuf::from("runs").join(&comp.config.name));
    let report = report::evaluate_checkpoints(&comp, &a.checkpoint, &dir)?;
    print!("{}", report.table_markdown);
    println!("report: {}", dir.join("report.md").display());
    Ok(())
}
