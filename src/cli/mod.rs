//! The `vadf` command line: one module per subcommand, each with its
//! arguments and what it runs.
use clap::{Parser, Subcommand};
use vadf_api::Result;

pub mod bench;
pub mod demo;
pub mod eval;
pub mod hvts;
pub mod import;
pub mod inspect;
pub mod plugins;
pub mod sim;
pub mod train;
pub mod validate;

/// `vadf`: the parsed command line.
#[derive(Parser)]
#[command(
    name = "vadf",
    version,
    about = "VADF: adaptive training (ALN) and inference (HVTS) for diffusion policies"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the registered plugins (built-in and, with --config or --load, dynamic).
    Plugins(plugins::Args),
    /// The main job: expert demos, ALN training, HVTS planning, fixed vs HVTS
    /// evaluation with DDPM and DDIM, and a report, on the embedded simulator.
    Demo(demo::Args),
    /// HVTS schedule tables.
    Hvts {
        #[command(subcommand)]
        what: hvts::Command,
    },
    /// Train the config's backbone on its dataset (ALN when the config says so).
    Train(train::Args),
    /// Evaluate checkpoints on the config's robot with every `[eval]` variant.
    Eval(eval::Args),
    /// The embedded simulator.
    Sim {
        #[command(subcommand)]
        what: sim::Command,
    },
    /// Look inside a configured model.
    Inspect {
        #[command(subcommand)]
        what: inspect::Command,
    },
    /// Benchmarks, each measured side by side in one run.
    Bench {
        #[command(subcommand)]
        what: bench::Command,
    },
    /// Convert a Diffusion Policy or LeRobot checkpoint into a vadf checkpoint directory.
    Import {
        #[command(subcommand)]
        from: import::Command,
    },
    /// Check a run config without running anything.
    Validate(validate::Args),
}

impl Cli {
    /// Runs the subcommand.
    pub fn run(self) -> Result<()> {
        match self.command {
            Command::Plugins(a) => plugins::run(a),
            Command::Demo(a) => demo::run(a),
            Command::Hvts { what } => hvts::run(what),
            Command::Train(a) => train::run(a),
            Command::Eval(a) => eval::run(a),
            Command::Sim { what } => sim::run(what),
            Command::Inspect { what } => inspect::run(what),
            Command::Bench { what } => bench::run(what),
            Command::Import { from } => import::run(from),
            Command::Validate(a) => validate::run(a),
        }
    }
}
