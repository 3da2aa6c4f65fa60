//! `vadf plugins`: every registered plugin, by kind.
use std::path::PathBuf;

use vadf_api::{Registry, Result};
use vadf_runtime::{dynamic, Composition};

/// Arguments of `vadf plugins`.
#[derive(clap::Args)]
pub struct Args {
    /// Also load the `[plugins]` libraries of this config.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Also load this plugin library.
    #[arg(long)]
    load: Vec<PathBuf>,
}

/// Prints the registry as a table.
pub fn run(a: Args) -> Result<()> {
    let mut registry = match &a.config {
        Some(c) => Composition::load(c)?.registry,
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
