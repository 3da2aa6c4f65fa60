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
    /// The main job: expert demos, ALN training, HVTS planning, fixed vs HVTS
    /// evaluation with DDPM and DDIM, and a report, on the embedded simulator.
    Demo {
        /// Output folder.
        #[arg(long, default_value = "runs/demo")]
        out: PathBuf,
        /// Evaluation episodes per variant (default: the demo config's 20).
        #[arg(long)]
        episodes: Option<usize>,
        /// Training steps (default: the demo config's).
        #[arg(long)]
        train_steps: Option<usize>,
        /// Also train with uniform samplers for the learning-curve comparison.
        #[arg(long)]
        compare_uniform: bool,
    },
    /// HVTS schedule tables.
    Hvts {
        #[command(subcommand)]
        what: HvtsCommand,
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
    /// The embedded simulator.
    Sim {
        #[command(subcommand)]
        what: SimCommand,
    },
    /// Look inside a configured model.
    Inspect {
        #[command(subcommand)]
        what: InspectCommand,
    },
    /// Benchmarks, each measured side by side in one run.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Convert a Diffusion Policy or LeRobot checkpoint into a vadf checkpoint directory.
    Import {
        #[command(subcommand)]
        from: ImportCommand,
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

#[derive(Subcommand)]
enum HvtsCommand {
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
    },
    /// Print a schedule table file.
    Show {
        /// The table file (TOML).
        table: PathBuf,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Forward latency (batch 1, 56) and chunk latency (DDPM-100, DDIM-10) of
    /// the config's backbone, each as a ratio to PyTorch eager on the same weights.
    Denoiser {
        /// The TOML config (default: examples/configs/bench-dpc-pusht.toml, Push-T DP-C).
        config: Option<PathBuf>,
        /// Timed forward passes per batch size.
        #[arg(long, default_value_t = vadf::bench::BenchIters::default().forward)]
        iters: usize,
        /// Timed chunks per scheduler.
        #[arg(long, default_value_t = vadf::bench::BenchIters::default().chunk)]
        chunk_iters: usize,
        /// Python with torch (default: $VADF_VENV/bin/python3, else python3).
        #[arg(long)]
        python: Option<PathBuf>,
        /// The PyTorch side (default: tools/bench_torch_denoiser.py).
        #[arg(long)]
        torch_script: Option<PathBuf>,
        /// Also write the results as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Uniform vs ALN(+reweight) from the same seeds: steps to a target
    /// validation loss, validation loss at the step budget, ALN's step-time overhead.
    Aln {
        /// The TOML config; its sampler tables are the ALN arm (default: examples/configs/bench-aln.toml).
        config: Option<PathBuf>,
        /// Seeds per arm (the config's seed, +1, ...).
        #[arg(long, default_value_t = 3)]
        seeds: usize,
        /// Steps per run (default: the config's train.steps).
        #[arg(long)]
        steps: Option<usize>,
        /// Target validation loss (default: the uniform arm's final mean val loss x 1.1).
        #[arg(long)]
        target_loss: Option<f64>,
        /// torch intra-op threads (default: tch's count).
        #[arg(long)]
        threads: Option<i32>,
        /// Output folder: report.json, report.md, val_loss.svg, runs/.
        #[arg(long, default_value = "runs/bench-aln")]
        out: PathBuf,
    },
    /// Fixed vs HVTS with DDPM and DDIM on the same seeds: success, mean N_d,
    /// latency, speedup vs fixed DDPM, against the paper's 1.35× / 2.46×.
    Hvts {
        /// The TOML config with the variants (default: runs/demo/config.toml, what `vadf demo` ran).
        config: Option<PathBuf>,
        /// Checkpoint directory (default: runs/demo/train/checkpoints/last, what `vadf demo` trains).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Episodes per variant (50 or more).
        #[arg(long, default_value_t = vadf::bench_hvts::MIN_EPISODES)]
        episodes: usize,
        /// Output folder.
        #[arg(long, default_value = "runs/bench-hvts")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum SimCommand {
    /// Write scripted-expert demonstrations as a Diffusion Policy replay buffer (zarr v2).
    Demos {
        /// Task: pick-place or push.
        #[arg(long, default_value = "pick-place")]
        task: String,
        /// Successful episodes to write.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Seed of the first episode (then +1 each).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also render one RGB frame per step (data/img).
        #[arg(long)]
        frames: bool,
        /// Frame size in pixels (square).
        #[arg(long, default_value_t = 96)]
        image_size: u32,
        /// Output zarr directory.
        #[arg(long)]
        out: PathBuf,
    },
}

fn sim_demos(
    task: &str,
    episodes: usize,
    seed: u64,
    frames: bool,
    image_size: u32,
    out: &std::path::Path,
) -> Result<()> {
    let task: vadf_sim::TaskKind = task.parse()?;
    let mut opts = vadf_sim::DemoOptions::new(task, episodes, seed);
    opts.with_frames = frames;
    opts.sim.image_size = vadf_sim::ImageSize {
        height: image_size,
        width: image_size,
    };
    let demos = vadf_sim::generate_demos(&opts)?;
    vadf_data::write_replay_zarr(&demos.buffer, out, &vadf_data::ReplayKeys::default())?;
    println!(
        "wrote {} episodes ({} steps, state {} / action {}{}) to {}",
        demos.buffer.n_episodes(),
        demos.buffer.len(),
        demos.buffer.state_dim,
        demos.buffer.action_dim,
        if frames {
            format!(", frames {image_size}x{image_size}")
        } else {
            String::new()
        },
        out.display()
    );
    Ok(())
}

#[derive(Subcommand)]
enum ImportCommand {
    /// A Diffusion Policy policy state_dict in safetensors (tools/export_dp_ckpt.py writes one).
    Dp {
        /// safetensors with `model.*` and `normalizer.params_dict.*`.
        #[arg(long)]
        state_dict: PathBuf,
        /// The vadf config the policy matches ([policy], [backbone] dp-unet, [noise]).
        #[arg(long)]
        config: PathBuf,
        /// Checkpoint directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Normaliser key of the low-dim observation.
        #[arg(long, default_value = "obs")]
        obs_key: String,
    },
    /// A LeRobot diffusion checkpoint directory (config.json + model.safetensors).
    Lerobot {
        /// The LeRobot checkpoint directory.
        #[arg(long)]
        dir: PathBuf,
        /// The vadf config the policy matches.
        #[arg(long)]
        config: PathBuf,
        /// Checkpoint directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Write identity normalisers when the checkpoint has no normaliser buffers.
        #[arg(long)]
        identity_normalizer: bool,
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
        Command::Demo {
            out,
            episodes,
            train_steps,
            compare_uniform,
        } => {
            let dir = vadf::demo::run(&vadf::demo::DemoOptions {
                out,
                episodes,
                train_steps,
                compare_uniform,
                plan_demos: 10,
            })?;
            println!("report: {}", dir.join("report.md").display());
            Ok(())
        }
        Command::Hvts {
            what:
                HvtsCommand::Plan {
                    config,
                    force,
                    demos,
                },
        } => {
            let comp = Composition::load(&config)?;
            for (file, shown) in vadf::demo::plan_all(&comp, demos, force)? {
                println!("{}\n{shown}", file.display());
            }
            Ok(())
        }
        Command::Hvts {
            what: HvtsCommand::Show { table },
        } => {
            print!(
                "{}",
                vadf_hvts::table::show(&vadf_hvts::table::load(&table)?)
            );
            Ok(())
        }
        Command::Sim {
            what:
                SimCommand::Demos {
                    task,
                    episodes,
                    seed,
                    frames,
                    image_size,
                    out,
                },
        } => sim_demos(&task, episodes, seed, frames, image_size, &out),
        Command::Bench {
            what:
                BenchCommand::Denoiser {
                    config,
                    iters,
                    chunk_iters,
                    python,
                    torch_script,
                    json,
                },
        } => {
            let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
            let config =
                config.unwrap_or_else(|| root.join("examples/configs/bench-dpc-pusht.toml"));
            let comp = Composition::load(&config)?;
            let python = python.unwrap_or_else(|| match std::env::var_os("VADF_VENV") {
                Some(v) => PathBuf::from(v).join("bin/python3"),
                None => PathBuf::from("python3"),
            });
            let script = torch_script.unwrap_or_else(|| root.join("tools/bench_torch_denoiser.py"));
            let iters = vadf::bench::BenchIters {
                forward: iters,
                chunk: chunk_iters,
            };
            let b = vadf::bench::bench_denoiser(&comp, iters, &python, &script)?;
            println!(
                "{} ({}), {} threads, iters {} forward / {} chunk",
                config.display(),
                b.backbone,
                b.threads,
                iters.forward,
                iters.chunk
            );
            print!("{}", b.table());
            match &b.torch {
                Ok(about) => println!("ratio = rust / torch; {about}"),
                Err(why) => println!("PyTorch comparison skipped: {why}"),
            }
            if let Some(p) = json {
                let s = serde_json::to_string_pretty(&b)
                    .map_err(|e| vadf_api::VadfError::invalid("bench json", e.to_string()))?;
                std::fs::write(&p, s).map_err(|e| vadf_api::VadfError::io(&p, e))?;
            }
            Ok(())
        }
        Command::Bench {
            what:
                BenchCommand::Aln {
                    config,
                    seeds,
                    steps,
                    target_loss,
                    threads,
                    out,
                },
        } => {
            let config = config.unwrap_or_else(|| {
                PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/configs/bench-aln.toml")
            });
            let r = vadf::bench_aln::bench_aln(&vadf::bench_aln::AlnBenchOptions {
                config,
                seeds,
                steps,
                target_loss,
                out: out.clone(),
                threads,
                verbose: true,
            })?;
            print!("{}\n{}", r.table(), r.notes());
            println!("report: {}", out.join("report.md").display());
            Ok(())
        }
        Command::Bench {
            what:
                BenchCommand::Hvts {
                    config,
                    checkpoint,
                    episodes,
                    out,
                },
        } => {
            let config = config.unwrap_or_else(|| PathBuf::from("runs/demo/config.toml"));
            let checkpoint =
                checkpoint.unwrap_or_else(|| PathBuf::from("runs/demo/train/checkpoints/last"));
            if !checkpoint.is_dir() {
                return Err(vadf_api::VadfError::invalid(
                    "--checkpoint",
                    format!(
                        "{} is not a checkpoint directory; run `vadf demo` first or pass --checkpoint",
                        checkpoint.display()
                    ),
                ));
            }
            let b = vadf::bench_hvts::bench_hvts(&config, &checkpoint, episodes, &out)?;
            print!("{}", b.markdown());
            println!("written: {}", out.join("bench-hvts.md").display());
            Ok(())
        }
        Command::Import { from } => {
            let (r, out) = match from {
                ImportCommand::Dp {
                    state_dict,
                    config,
                    out,
                    obs_key,
                } => (
                    vadf::import::import_dp(&state_dict, &config, &out, &obs_key)?,
                    out,
                ),
                ImportCommand::Lerobot {
                    dir,
                    config,
                    out,
                    identity_normalizer,
                } => (
                    vadf::import::import_lerobot(&dir, &config, &out, identity_normalizer)?,
                    out,
                ),
            };
            println!(
                "{}: {} tensors, {} parameters; normalisers from {}; {} source tensors unused",
                out.display(),
                r.tensors,
                vadf::inspect::thousands(r.parameters),
                r.normalizer_source,
                r.unused.len()
            );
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
