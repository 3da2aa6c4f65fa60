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
    /// Episodes to film per variant (overrides `[eval] videos`): GIFs under
    /// OUT/videos, linked from report.md. The robot must show frames (the
    /// sim: `--set robot.obs_image=true`).
    #[arg(long)]
    video: Option<usize>,
    /// Where to write eval.json and report.md (default: runs/<name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the rows as JSON (report.json's `rows` and `plots`, and the
    /// report's path) instead of the Markdown table.
    #[arg(long)]
    json: bool,
    /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
    #[command(flatten)]
    plugins: super::ConfigArgs,
}

/// Evaluates and prints the table (or, with `--json`, the rows as JSON).
pub fn run(a: Args) -> Result<()> {
    let mut comp = a.plugins.compose(&a.config)?;
    if let Some(n) = a.episodes {
        let eval = comp.config.eval.get_or_insert_with(toml::Table::new);
        eval.insert("episodes".into(), toml::Value::Integer(n as i64));
    }
    if let Some(n) = a.video {
        let eval = comp.config.eval.get_or_insert_with(toml::Table::new);
        eval.insert("videos".into(), toml::Value::Integer(n as i64));
    }
    let dir = a
        .out
        .unwrap_or_else(|| PathBuf::from("runs").join(&comp.config.name));
    let report = report::evaluate_checkpoints(&comp, &a.checkpoint, &dir)?;
    let md = dir.join("report.md");
    if a.json {
        let out = serde_json::json!({ "rows": report.rows, "plots": report.plots, "report": md });
        let text = serde_json::to_string_pretty(&out)
            .map_err(|e| vadf_api::VadfError::invalid("eval rows", e.to_string()))?;
        println!("{text}");
    } else {
        print!("{}", report.table_markdown);
        println!("report: {}", md.display());
    }
    Ok(())
}
