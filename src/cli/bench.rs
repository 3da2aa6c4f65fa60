//! `vadf bench`: the benchmarks, each measured side by side in one run.
//! Default configs are built into the binary, so an installed `vadf` runs
//! them from any folder.
use std::path::{Path, PathBuf};

use vadf_api::{Result, VadfError};
use vadf_runtime::Composition;

use crate::bench;

/// The Push-T DP-C config `vadf bench denoiser` times by default.
const BENCH_DPC_PUSHT: &str = include_str!("../../examples/configs/bench-dpc-pusht.toml");
/// The run config `vadf bench aln` trains and evaluates by default.
const BENCH_ALN: &str = include_str!("../../examples/configs/bench-aln.toml");

/// `vadf bench` subcommands.
#[derive(clap::Subcommand)]
pub enum Command {
    /// Forward latency (batch 1, 56) and chunk latency (DDPM-100, DDIM-10) of
    /// the config's backbone, each as a ratio to PyTorch eager on the same weights.
    Denoiser {
        /// The TOML config (default: the built-in examples/configs/bench-dpc-pusht.toml, Push-T DP-C).
        config: Option<PathBuf>,
        /// Timed forward passes per batch size.
        #[arg(long, default_value_t = bench::denoiser::BenchIters::default().forward)]
        iters: usize,
        /// Timed chunks per scheduler.
        #[arg(long, default_value_t = bench::denoiser::BenchIters::default().chunk)]
        chunk_iters: usize,
        /// Python with torch (default: $VADF_VENV/bin/python3, else $VIRTUAL_ENV's, else python3).
        #[arg(long)]
        python: Option<PathBuf>,
        /// The PyTorch side (default: the built-in copy of tools/bench_torch_denoiser.py).
        #[arg(long)]
        torch_script: Option<PathBuf>,
        /// Print the results as JSON on stdout instead of the table.
        #[arg(long)]
        json: bool,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
    /// One training step of the config (batch, optimiser, EMA, clipping as
    /// configured; uniform timesteps and episodes) against Diffusion Policy's
    /// training step in PyTorch eager on the same weights and data, same
    /// threads: step time, samples/s, peak RSS.
    Train {
        /// The TOML config (its [dataset], else random episodes of its shapes).
        config: PathBuf,
        /// Timed steps per side.
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Untimed steps first, per side.
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// Rounds, the sides alternating (per-round ratios show the machine's drift).
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Python with torch (default: $VADF_VENV/bin/python3, else $VIRTUAL_ENV's, else python3).
        #[arg(long)]
        python: Option<PathBuf>,
        /// The PyTorch side (default: the built-in copy of tools/bench_torch_train.py).
        #[arg(long)]
        torch_script: Option<PathBuf>,
        /// Print the results as JSON on stdout instead of the table.
        #[arg(long)]
        json: bool,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
    /// Task success vs training steps of each training-time sampler arm
    /// (uniform, importance, min-snr, kim, ALN mean / sum at the paper's λ,
    /// ALN at the swept λ; each with and without re-weighting), 3 seeds,
    /// every M steps on the sim with fixed DDPM and DDIM; steps to a target
    /// success, paired tests against uniform, validation loss, π(k), overhead.
    Aln {
        /// The TOML run config (default: the built-in examples/configs/bench-aln.toml).
        config: Option<PathBuf>,
        /// The quick preset: 5 arms x 3 seeds x 200 steps, 6 episodes (a smoke run, under 10 min).
        #[arg(long)]
        quick: bool,
        /// Arms, comma-separated (default: all 14; names: uniform, importance, min-snr, kim,
        /// aln-mean, aln-sum, aln-best, each also with `+rw`).
        #[arg(long, value_delimiter = ',')]
        arms: Option<Vec<String>>,
        /// Training seeds per arm (the config's seed, +1, ...).
        #[arg(long)]
        seeds: Option<usize>,
        /// Steps per run (default: the config's train.steps).
        #[arg(long)]
        steps: Option<usize>,
        /// Evaluate every M steps (checkpoints at M, 2M, ..., and the last step).
        #[arg(long)]
        eval_every: Option<usize>,
        /// Episodes per schedule and checkpoint (default: the config's [eval] episodes).
        #[arg(long)]
        episodes: Option<usize>,
        /// Success rate of "steps to target" (default 0.8).
        #[arg(long)]
        target_success: Option<f64>,
        /// λ values swept for aln-best, comma-separated (default 0.1,1,10).
        #[arg(long, value_delimiter = ',')]
        lambdas: Option<Vec<f64>>,
        /// Training seed of the λ sweep (default 100; not a training seed of the arms).
        #[arg(long)]
        sweep_seed: Option<u64>,
        /// torch intra-op threads (default: tch's count).
        #[arg(long)]
        threads: Option<i32>,
        /// Output folder (default: runs/bench-aln, with --quick runs/bench-aln-quick).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print report.json's content on stdout instead of the tables.
        #[arg(long)]
        json: bool,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
    /// Each HVTS variant against its twin (fixed DDPM-50 / DDIM-25, same noise
    /// table) on the same seeds: success with Wilson intervals, latency of the
    /// policy and the scheduler, speedups per chunk and per episode; the
    /// paper's 1.35× / 2.46× beside. `--sweep`: the sensitivity tables.
    Hvts {
        /// The TOML config with the variants (default: runs/demo/config.toml, what `vadf demo` ran).
        config: Option<PathBuf>,
        /// Checkpoint directory (default: runs/demo/train/checkpoints/last,
        /// what `vadf demo` trains); repeat it for several training seeds
        /// (rows: mean ± std over them, success pooled).
        #[arg(long)]
        checkpoint: Vec<PathBuf>,
        /// Episodes per variant and checkpoint (50 or more).
        #[arg(long, default_value_t = bench::hvts::MIN_EPISODES)]
        episodes: usize,
        /// Output folder.
        #[arg(long, default_value = "runs/bench-hvts")]
        out: PathBuf,
        /// The sensitivity tables instead: N_a × N_d ranges and K, each
        /// against the DDPM-50 twin (written under OUT/sweep).
        #[arg(long)]
        sweep: bool,
        /// Print the results as JSON on stdout instead of the tables (what
        /// the JSON file beside the Markdown holds).
        #[arg(long)]
        json: bool,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
    /// Pipelined inference (`[eval] pipeline`) against the sequential rollout
    /// on the same seeds, the robot paced to its control period of wall time:
    /// the robot's wait per hand-over, success with intervals, episode time,
    /// the action jump at hand-overs.
    Pipeline {
        /// The TOML config (default: runs/demo/config.toml, what `vadf demo` ran).
        config: Option<PathBuf>,
        /// Checkpoint directory (default: runs/demo/train/checkpoints/last).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Episodes per variant and rollout (each in real time: a 300-step
        /// episode at 10 Hz takes 30 s).
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        /// A variant to run, by label; repeat it (default: every variant of the config).
        #[arg(long)]
        variant: Vec<String>,
        /// Steps before the current chunk's end at which the next one is
        /// predicted (default: the config's [eval] pipeline, else 2).
        #[arg(long)]
        lead_steps: Option<usize>,
        /// Actions blended at the hand-over (default: the config's, else 2).
        #[arg(long)]
        blend_steps: Option<usize>,
        /// Wall time per robot step, ms (default: the robot's control period).
        #[arg(long)]
        period_ms: Option<f64>,
        /// Output folder.
        #[arg(long, default_value = "runs/bench-pipeline")]
        out: PathBuf,
        /// Print the results as JSON on stdout instead of the table.
        #[arg(long)]
        json: bool,
        /// `--allow-plugin PATH` (plugin libraries it may load), `--set KEY=VALUE` (overrides).
        #[command(flatten)]
        plugins: super::ConfigArgs,
    },
}

/// Writes a built-in config into `out` (so the run records what it ran) and returns its path.
fn built_in_config(out: &Path, name: &str, text: &str) -> Result<PathBuf> {
    std::fs::create_dir_all(out).map_err(|e| VadfError::io(out, e))?;
    let path = out.join(name);
    crate::report::write_text(&path, text)?;
    Ok(path)
}

/// Runs the benchmark and prints its table.
pub fn run(c: Command) -> Result<()> {
    match c {
        Command::Denoiser {
            config,
            iters,
            chunk_iters,
            python,
            torch_script,
            json,
            plugins,
        } => {
            let (shown, comp) = denoiser_config(config.as_deref(), &plugins)?;
            let python = python.unwrap_or_else(super::venv_python);
            let iters = bench::denoiser::BenchIters {
                forward: iters,
                chunk: chunk_iters,
            };
            let b =
                bench::denoiser::bench_denoiser(&comp, iters, &python, torch_script.as_deref())?;
            if json {
                return print_json(&b);
            }
            print_denoiser(&shown, &b, iters);
        }
        Command::Train {
            config,
            steps,
            warmup,
            rounds,
            python,
            torch_script,
            json,
            plugins,
        } => {
            let comp = plugins.compose(&config)?;
            let python = python.unwrap_or_else(super::venv_python);
            let side = bench::train::TorchTrainSide {
                python: &python,
                script: torch_script.as_deref(),
            };
            let b = bench::train::bench_train(&comp, steps, warmup, rounds, &side)?;
            if json {
                return print_json(&b);
            }
            println!(
                "{} ({}), batch {}, {} threads, {} rounds of {} timed steps per side ({} warm-up); data: {}",
                config.display(),
                b.backbone,
                b.batch,
                b.threads,
                b.rounds,
                b.steps,
                b.warmup,
                b.data
            );
            print!("{}", b.table());
            match &b.torch {
                Ok((about, _)) => println!("ratio = vadf / torch; {about}"),
                Err(why) => println!("PyTorch side skipped: {why}"),
            }
        }
        Command::Aln {
            config,
            quick,
            arms,
            seeds,
            steps,
            eval_every,
            episodes,
            target_success,
            lambdas,
            sweep_seed,
            threads,
            out,
            json,
            plugins,
        } => {
            let mut plan = if quick {
                bench::aln::BenchPlan::quick()
            } else {
                bench::aln::BenchPlan::full()
            };
            plan.arms = arms.unwrap_or(plan.arms);
            plan.seeds = seeds.unwrap_or(plan.seeds);
            plan.steps = steps.or(plan.steps);
            plan.eval_every = eval_every.unwrap_or(plan.eval_every);
            plan.episodes = episodes.or(plan.episodes);
            plan.target_success = target_success.unwrap_or(plan.target_success);
            plan.lambdas = lambdas.unwrap_or(plan.lambdas);
            plan.sweep_seed = sweep_seed.unwrap_or(plan.sweep_seed);
            let out = out.unwrap_or_else(|| {
                PathBuf::from(if quick {
                    "runs/bench-aln-quick"
                } else {
                    "runs/bench-aln"
                })
            });
            let config = match config {
                Some(c) => c,
                None => built_in_config(&out, "bench-aln.toml", BENCH_ALN)?,
            };
            let r = bench::aln::bench_aln(&bench::aln::AlnBenchOptions {
                config,
                plan,
                out: out.clone(),
                threads,
                verbose: true,
                allow: plugins.list()?,
            })?;
            if json {
                return print_json(&r);
            }
            print!("{}\n{}", r.notes(), r.tables(false));
            println!("report: {}", out.join("report.md").display());
        }
        Command::Hvts {
            config,
            checkpoint,
            episodes,
            out,
            sweep,
            json,
            plugins,
        } => {
            let config = config.unwrap_or_else(|| PathBuf::from("runs/demo/config.toml"));
            let checkpoints = hvts_checkpoints(checkpoint)?;
            if sweep {
                let out = out.join("sweep");
                let s = bench::sweep::bench_sweep(
                    &config,
                    &checkpoints,
                    episodes,
                    &out,
                    &plugins.list()?,
                )?;
                if json {
                    return print_json(&s);
                }
                print!("{}", s.markdown());
                println!("written: {}", out.join("sweep.md").display());
                return Ok(());
            }
            let b =
                bench::hvts::bench_hvts(&config, &checkpoints, episodes, &out, &plugins.list()?)?;
            if json {
                return print_json(&b);
            }
            print!("{}", b.markdown());
            println!("written: {}", out.join("bench-hvts.md").display());
        }
        Command::Pipeline {
            config,
            checkpoint,
            episodes,
            variant,
            lead_steps,
            blend_steps,
            period_ms,
            out,
            json,
            plugins,
        } => {
            let config = config.unwrap_or_else(|| PathBuf::from("runs/demo/config.toml"));
            let checkpoint = hvts_checkpoints(checkpoint.into_iter().collect())?.remove(0);
            let opts = bench::pipeline::PipelineBenchOptions {
                episodes,
                variants: variant,
                lead_steps,
                blend_steps,
                period_ms,
            };
            let b = bench::pipeline::bench_pipeline(
                &config,
                &checkpoint,
                &opts,
                &out,
                &plugins.list()?,
            )?;
            if json {
                return print_json(&b);
            }
            print!("{}", b.markdown());
            println!("written: {}", out.join("bench-pipeline.md").display());
        }
    }
    Ok(())
}

/// `--json`: the results, pretty-printed, on stdout.
fn print_json<T: serde::Serialize>(value: &T) -> Result<()> {
    let js = serde_json::to_string_pretty(value)
        .map_err(|e| vadf_api::VadfError::invalid("bench results", e.to_string()))?;
    println!("{js}");
    Ok(())
}

/// The denoiser bench's config (the given file, else the built-in Push-T
/// DP-C), composed, and how the output names it.
fn denoiser_config(
    config: Option<&Path>,
    plugins: &super::ConfigArgs,
) -> Result<(String, Composition)> {
    Ok(match config {
        Some(c) => (c.display().to_string(), plugins.compose(c)?),
        None => {
            let name = Path::new("<built-in bench-dpc-pusht.toml>");
            (
                "bench-dpc-pusht.toml (built in)".into(),
                Composition::from_str(name, BENCH_DPC_PUSHT)?,
            )
        }
    })
}

/// Prints the denoiser bench: a header line, the table, the PyTorch note.
fn print_denoiser(
    shown: &str,
    b: &bench::denoiser::DenoiserBench,
    iters: bench::denoiser::BenchIters,
) {
    println!(
        "{shown} ({}), {} threads, iters {} forward / {} chunk",
        b.backbone, b.threads, iters.forward, iters.chunk
    );
    print!("{}", b.table());
    match &b.torch {
        Ok(about) => println!("ratio = rust / torch; {about}"),
        Err(why) => println!("PyTorch comparison skipped: {why}"),
    }
}

/// The HVTS bench's checkpoints (default: what `vadf demo` trains), each a directory.
fn hvts_checkpoints(checkpoints: Vec<PathBuf>) -> Result<Vec<PathBuf>> {
    let checkpoints = if checkpoints.is_empty() {
        vec![PathBuf::from("runs/demo/train/checkpoints/last")]
    } else {
        checkpoints
    };
    for c in &checkpoints {
        if !c.is_dir() {
            return Err(VadfError::invalid(
                "--checkpoint",
                format!(
                    "{} is not a checkpoint directory; run `vadf demo` first or pass --checkpoint",
                    c.display()
                ),
            ));
        }
    }
    Ok(checkpoints)
}
