//! The `vadf` application over `vadf-runtime`: the command line ([`cli`],
//! one module per subcommand), the benchmarks ([`bench`]) and the reports
//! ([`report`]). It links every built-in plugin crate, so their
//! registrations are visible to the runtime's registry.
#![warn(missing_docs)]

pub mod bench;
pub mod cli;
mod plugins_linked;
pub mod report;

pub use vadf_runtime::{error_chain, Composition};
