//! `vadf validate`: check a config without running anything.
use std::path::PathBuf;

use vadf_api::Result;
use vadf_runtime::Composition;

/// Arguments of `vadf validate`.
#[derive(clap::Args)]
pub struct Args {
    /// The TOML config.
    config: PathBuf,
}

/// Prints what was checked.
pub fn run(a: Args) -> Result<()> {
    let comp = Composition::load(&a.config)?;
    for line in comp.validate()? {
        println!("ok  {line}");
    }
    println!("{}: valid", a.config.display());
    Ok(())
}
