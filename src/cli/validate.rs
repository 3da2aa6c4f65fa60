//! `vadf validate`: check a config without running anything, and without
//! loading its plugin libraries.
use std::path::PathBuf;

use vadf_api::Result;
use vadf_runtime::{Composition, NOT_CHECKED};

/// Arguments of `vadf validate`.
#[derive(clap::Args)]
pub struct Args {
    /// The TOML config.
    config: PathBuf,
    /// Override a config key (repeatable), as the other commands do: `--set train.lr=1e-4`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

/// Prints what was checked (`ok`) and what was not (`--`, with why).
pub fn run(a: Args) -> Result<()> {
    let comp = Composition::load_with(&a.config, &a.set)?;
    for line in comp.validate()? {
        match line.strip_prefix(NOT_CHECKED) {
            Some(rest) => println!("--  {rest}"),
            None => println!("ok  {line}"),
        }
    }
    println!("{}: valid", a.config.display());
    Ok(())
}
