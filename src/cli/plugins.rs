//! `vadf plugins`: every registered plugin, by kind; `vadf plugins allow
//! PATH` allows a plugin library for good.
use std::path::PathBuf;

use vadf_api::{Registry, Result, VadfError};
use vadf_runtime::{allow, dynamic, AllowList};

/// Arguments of `vadf plugins`.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct Args {
    #[command(subcommand)]
    what: Option<Command>,
    /// Also load the `[plugins]` libraries of this config (each must be allowed).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Also load this plugin library (naming it here allows it).
    #[arg(long)]
    load: Vec<PathBuf>,
    /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
    #[command(flatten)]
    plugins: super::ConfigArgs,
}

/// `vadf plugins` subcommands.
#[derive(clap::Subcommand)]
enum Command {
    /// Allow a plugin library for good: adds its canonical path to the
    /// user's allow list ($XDG_CONFIG_HOME/vadf/allowed-plugins, else
    /// ~/.config/vadf/allowed-plugins). Loading a library runs its code.
    Allow {
        /// The library (`lib<name>.so`).
        path: PathBuf,
    },
}

/// Prints the registry as a table, or allows a library.
pub fn run(a: Args) -> Result<()> {
    if let Some(Command::Allow { path }) = a.what {
        let file = AllowList::user_file().ok_or_else(|| {
            VadfError::invalid(
                "plugin allow list",
                "neither XDG_CONFIG_HOME nor HOME is set to an absolute path; set one",
            )
        })?;
        let lib = allow::add_to_file(&file, &path)?;
        println!("allowed {} (in {})", lib.display(), file.display());
        return Ok(());
    }
    let mut registry = match &a.config {
        Some(c) => a.plugins.compose(c)?.registry,
        None => Registry::with_builtins()?,
    };
    for lib in &a.load {
        dynamic::load_library(lib, &mut registry)?;
    }
    print!("{}", plugins_table(&registry));
    Ok(())
}

/// Renders the registry as a table for `vadf plugins`.
pub fn plugins_table(registry: &vadf_api::Registry) -> String {
    let rows: Vec<[String; 4]> = registry
        .list()
        .into_iter()
        .map(|r| {
            [
                r.entry.kind().to_string(),
                r.entry.name.to_string(),
                r.origin.to_string(),
                r.entry.description.to_string(),
            ]
        })
        .collect();
    let head = ["KIND", "NAME", "ORIGIN", "DESCRIPTION"].map(String::from);
    let mut w = [0usize; 4];
    for row in std::iter::once(&head).chain(rows.iter()) {
        for (i, c) in row.iter().enumerate() {
            w[i] = w[i].max(c.chars().count());
        }
    }
    let mut out = String::new();
    for row in std::iter::once(&head).chain(rows.iter()) {
        let line = format!(
            "{:<w0$}  {:<w1$}  {:<w2$}  {}",
            row[0],
            row[1],
            row[2],
            row[3],
            w0 = w[0],
            w1 = w[1],
            w2 = w[2]
        );
        out.push_str(line.trim_end());
        out.push('\n');
    }
    if rows.is_empty() {
        out.push_str("(no plugins registered)\n");
    }
    out
}
