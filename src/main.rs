//! The `vadf` command line.
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use vadf::{error_chain, Composition};
use vadf_api::{Registry, Result};

#[derive(Parser)]
#[command(
    name = "vadf",
    version,
    about = "VADF: adaptive training (ALN) and inference (HVTS) for diffusion policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the registered plugins (built-in and, with --config or --load, dynamic).
    Plugins {
        /// Also load the `[plugins]` libraries of this config.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Also load this plugin library.
        #[arg(long)]
        load: Vec<PathBuf>,
    },
    /// Train the config's backbone on its dataset (ALN when the config says so).
    Train {
        /// The TOML config.
        config: PathBuf,
        /// Run directory (default: runs/<name>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Continue from this checkpoint directory.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Train once per seed (comma-separated) into <run_dir>/seed-<s>.
        #[arg(long, value_delimiter = ',')]
        seeds: Vec<u64>,
    },
    /// Evaluate checkpoints on the config's robot with every `[eval]` variant.
    Eval {
        /// The TOML config.
        config: PathBuf,
        /// Checkpoint directories (one per training seed: tables show mean ± std over them).
        #[arg(long, required = true, num_args = 1..)]
        checkpoint: Vec<PathBuf>,
        /// Episodes per variant (overrides `[eval] episodes`).
        #[arg(long)]
        episodes: Option<usize>,
        /// Where to write eval.json and report.md (default: runs/<name>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Look inside a configured model.
    Inspect {
        #[command(subcommand)]
        what: InspectCommand,
    },
    /// Check a run config without running anything.
    Validate {
        /// The TOML config.
        config: PathBuf,
    },
}

#[derive(Subcommand)]
enum InspectCommand {
    /// Parameter count of the config's backbone, total and per module.
    Params {
        /// The TOML config.
        config: PathBuf,
    },
    /// Run a checkpoint's network on inputs from a safetensors file
    /// (`sample`, `timestep`, and `obs` or `cond`); writes `output`.
    Forward {
        /// Checkpoint directory.
        checkpoint: PathBuf,
        /// safetensors file of inputs.
        #[arg(long)]
        inputs: PathBuf,
        /// safetensors file to write.
        #[arg(long)]
        out: PathBuf,
        /// Use the raw model weights instead of the EMA weights.
        #[arg(long)]
        model_weights: bool,
    },
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train {
            config,
            run_dir,
            resume,
            seeds,
        } => {
            let comp = Composition::load(&config)?;
            let dir = run_dir.unwrap_or_else(|| PathBuf::from("runs").join(&comp.config.name));
            if seeds.is_empty() {
                let s = vadf::run::train(&comp, &dir, resume)?;
                println!(
                    "trained {} steps: loss {:.5}, val {:?} -> {}",
                    s.steps,
                    s.final_loss,
                    s.final_val_loss,
                    dir.display()
                );
            } else {
                for seed in seeds {
                    let mut c = Composition::load(&config)?;
                    c.config.seed = seed;
                    let d = dir.join(format!("seed-{seed}"));
                    let s = vadf::run::train(&c, &d, resume.clone())?;
                    println!(
                        "seed {seed}: loss {:.5}, val {:?} -> {}",
                        s.final_loss,
                        s.final_val_loss,
                        d.display()
                    );
                }
            }
            Ok(())
        }
        Command::Eval {
            config,
            checkpoint,
            episodes,
            out,
        } => {
            let mut comp = Composition::load(&config)?;
            if let Some(n) = episodes {
                let eval = comp.config.eval.get_or_insert_with(toml::Table::new);
                eval.insert("episodes".into(), toml::Value::Integer(n as i64));
            }
            let dir = out.unwrap_or_else(|| PathBuf::from("runs").join(&comp.config.name));
            let report = vadf::report::evaluate_checkpoints(&comp, &checkpoint, &dir)?;
            print!("{}", report.table_markdown);
            println!("report: {}", dir.join("report.md").display());
            Ok(())
        }
        Command::Plugins { config, load } => {
            let mut registry = match &config {
                Some(c) => Composition::load(c)?.registry,
                None => Registry::with_builtins()?,
            };
            for lib in &load {
                vadf::dynamic::load_library(lib, &mut registry)?;
            }
            print!("{}", vadf::plugins_table(&registry));
            Ok(())
        }
        Command::Inspect {
            what: InspectCommand::Params { config },
        } => {
            let comp = Composition::load(&config)?;
            let count = vadf::inspect::param_count(&comp)?;
            for (module, n) in &count.by_module {
                println!("{module:<32} {:>14}", vadf::inspect::thousands(*n));
            }
            println!(
                "{} parameters: {}",
                count.backbone,
                vadf::inspect::thousands(count.total)
            );
            Ok(())
        }
        Command::Inspect {
            what:
                InspectCommand::Forward {
                    checkpoint,
                    inputs,
                    out,
                    model_weights,
                },
        } => {
            let w = if model_weights {
                vadf::checkpoint::Weights::Model
            } else {
                vadf::checkpoint::Weights::Ema
            };
            vadf::inspect::forward(&checkpoint, &inputs, &out, w)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Validate { config } => {
            let comp = Composition::load(&config)?;
            for line in comp.validate()? {
                println!("ok  {line}");
            }
            println!("{}: valid", config.display());
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("VADF_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}
