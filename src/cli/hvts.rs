//! `vadf hvts`: plan and show HVTS schedule tables.
use std::path::PathBuf;

use vadf_api::{DemoTrace, PluginKind, Result, VadfError};
use vadf_runtime::eval::{eval_options, resolve};
use vadf_runtime::Composition;

/// `vadf hvts` subcommands.
#[derive(clap::Subcommand)]
pub enum Command {
    /// Plan every HVTS schedule table the config names (its oracle, its demos).
    Plan {
        /// The TOML config.
        config: PathBuf,
        /// Re-plan even when the table file exists.
        #[arg(long)]
        force: bool,
        /// Demonstrations given to the oracle.
        #[arg(long, default_value_t = 10)]
        demos: usize,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
    /// Print a schedule table file.
    Show {
        /// The table file (TOML).
        table: PathBuf,
    },
}

/// Runs the subcommand.
pub fn run(c: Command) -> Result<()> {
    match c {
        Command::Plan {
            config,
            force,
            demos,
            plugins,
        } => {
            let comp = plugins.compose(&config)?;
            for (file, shown) in plan_all(&comp, demos, force)? {
                println!("{}\n{shown}", file.display());
            }
        }
        Command::Show { table } => {
            print!(
                "{}",
                vadf_hvts::table::show(&vadf_hvts::table::load(&table)?)
            );
        }
    }
    Ok(())
}

/// Every `hvts` scheduler table of a config (top level and eval variants):
/// `(key path, table)`.
pub fn hvts_tables(comp: &Composition) -> Result<Vec<(String, toml::Table)>> {
    let mut out = Vec::new();
    let is_hvts = |t: &toml::Table| t.get("kind").and_then(|k| k.as_str()) == Some("hvts");
    if let Some(t) = comp.table("scheduler") {
        if is_hvts(t) {
            out.push(("scheduler".to_string(), t.clone()));
        }
    }
    let opts = eval_options(comp)?;
    if !opts.variants.is_empty() {
        for v in resolve(comp, &opts)? {
            if is_hvts(&v.scheduler) {
                out.push((format!("{}scheduler", v.key), v.scheduler));
            }
        }
    }
    Ok(out)
}

/// The first `n` demonstrations of the config's dataset, as oracles see them.
pub fn planning_demos(comp: &Composition, n: usize) -> Result<Vec<DemoTrace>> {
    let dataset = comp.registry.build_dataset(
        &comp.context("dataset")?,
        comp.require("dataset", "planning")?,
    )?;
    let buffer = dataset.load()?;
    Ok((0..n.min(buffer.n_episodes()))
        .map(|i| dataset.demo(&buffer, i))
        .collect())
}

/// `vadf hvts plan`: plans (or, without `force`, reuses) every HVTS schedule
/// table the config names; returns `(table file, rendered table)`.
pub fn plan_all(comp: &Composition, n_demos: usize, force: bool) -> Result<Vec<(PathBuf, String)>> {
    let tables = hvts_tables(comp)?;
    if tables.is_empty() {
        return Err(VadfError::Config {
            file: comp.file.clone(),
            key: "scheduler".into(),
            message:
                "no scheduler of kind `hvts` (at [scheduler] or in [[eval.variants]]) to plan for"
                    .into(),
        });
    }
    let demos = planning_demos(comp, n_demos)?;
    let mut out: Vec<(PathBuf, String)> = Vec::new();
    for (key, table) in tables {
        let ctx = comp.context(&key)?;
        let file = table
            .get("table")
            .and_then(|t| t.as_str())
            .map(|t| ctx.resolve_path(t));
        if file
            .as_ref()
            .is_some_and(|f| out.iter().any(|(g, _)| g == f))
        {
            continue;
        }
        comp.registry
            .validate(&ctx, PluginKind::Scheduler, &table)?;
        let t = vadf_hvts::table::plan_for_config(&ctx, &table, demos.clone(), force)?;
        out.push((file.unwrap_or_default(), vadf_hvts::table::show(&t)));
    }
    Ok(out)
}
