//! The `vadf` command line: one module per subcommand, each with its
//! arguments and what it runs.
use std::path::{Path, PathBuf};

use clap::{Parser, Subcommand};
use vadf_api::Result;
use vadf_runtime::{AllowList, Composition};

pub mod bench;
pub mod demo;
pub mod eval;
pub mod hvts;
pub mod import;
pub mod inspect;
mod launch;
pub mod plugins;
pub mod sim;
pub mod train;
pub mod validate;

/// The project's Python (with torch): `$VADF_VENV/bin/python3`, else the
/// active virtualenv's (`$VIRTUAL_ENV`, as scripts/env.sh sets it), else `python3`.
pub(crate) fn venv_python() -> PathBuf {
    match std::env::var_os("VADF_VENV").or_else(|| std::env::var_os("VIRTUAL_ENV")) {
        Some(v) => PathBuf::from(v).join("bin/python3"),
        None => PathBuf::from("python3"),
    }
}

/// Logs to stderr, filtered by `VADF_LOG` when set, else at `level`
/// (`warn` unless `-v`/`-q` say otherwise): the `vadf` binary's and the
/// bench binaries' logging.
pub fn init_logging(level: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("VADF_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level)),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// `--allow-plugin PATH` and `--set KEY=VALUE` of the subcommands that read a config: a config's
/// `[plugins] load` library is loaded only when allowed here or in the
/// user's allow-list file (`vadf plugins allow PATH`); and `--set` overrides.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ConfigArgs {
    /// Allow loading this plugin library that the config's `[plugins] load`
    /// names (repeatable); `vadf plugins allow PATH` allows one for good.
    #[arg(long = "allow-plugin", value_name = "PATH")]
    pub allow_plugin: Vec<PathBuf>,
    /// Override a config key: `--set train.batch_size=64`, `--set
    /// noise.kind=ddim`, `--set eval.variants.0.label="x"` (repeatable; a
    /// TOML value, else a string; checked by the config's schema).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl ConfigArgs {
    /// The user's allow-list file plus the `--allow-plugin` paths, for
    /// commands that read their config themselves: they refuse `--set`.
    pub fn list(&self) -> Result<AllowList> {
        if let Some(s) = self.set.first() {
            return Err(vadf_api::VadfError::invalid(
                "--set",
                format!("`--set {s}`: this command does not apply overrides; edit the config file"),
            ));
        }
        self.allow_list()
    }

    fn allow_list(&self) -> Result<AllowList> {
        AllowList::user_and(&self.allow_plugin)
    }

    /// Reads the config `file` with the `--set` overrides and loads its
    /// plugin libraries, each only if allowed.
    pub fn compose(&self, file: &Path) -> Result<Composition> {
        let mut comp = Composition::load_with(file, &self.set)?;
        comp.load_plugins(&self.allow_list()?)?;
        Ok(comp)
    }
}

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
    /// More log lines on stderr: -v info, -vv debug, -vvv trace (VADF_LOG overrides).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Errors only on stderr (no warnings).
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
}

impl Cli {
    /// The log level `-v`/`-q` ask for (`warn` without either).
    pub fn log_level(&self) -> &'static str {
        match (self.quiet, self.verbose) {
            (true, _) => "error",
            (false, 0) => "warn",
            (false, 1) => "info",
            (false, 2) => "debug",
            (false, _) => "trace",
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// List the registered plugins (built-in and, with --config or --load,
    /// dynamic), or allow a plugin library for good (`vadf plugins allow PATH`).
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
