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
}

/// Prints what was checked (`ok`) and what was not (`--`, with why).
pub fn run(a: Args) -> Result<()> {
    let comp = Composition::load(&a.config)?;
    for line in comp.validate()? {
        match line.strip_prefix(NOT_CHECKED) {
            Some(rest) => println!("--  {rest}"),
            None => println!("ok  {line}"),
        }
    }
    println!("{}: valid", a.config.display());
    Ok(())
}
