//! The `vlm` stage oracle in closed loop (`vadf::bench::hvts_vlm`), against
//! the VLM server test double on the OpenAI wire format. A bench target, not
//! a `vadf bench` subcommand: the double is a test-only crate, never linked
//! into `vadf`.
//!
//! ```text
//! cargo bench --profile dev --bench hvts_vlm -- --checkpoint runs/demo/train/checkpoints/last
//! ```
use std::path::PathBuf;

use clap::Parser;
use vadf::bench::hvts_vlm::{self, Setting, VlmBenchOptions};
use vadf_test_double::{VlmTestDouble, Wire};

#[path = "support/endpoint.rs"]
mod endpoint;
use endpoint::Double;

/// The closed-loop VLM benchmark.
#[derive(Parser)]
struct Args {
    /// The config (default: what `vadf demo` ran).
    #[arg(long, default_value = "runs/demo/config.toml")]
    config: PathBuf,
    /// Checkpoint directory.
    #[arg(long, default_value = "runs/demo/train/checkpoints/last")]
    checkpoint: PathBuf,
    /// Episodes per non-blocking setting and per reference row.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Episodes per blocking setting (each classification stalls the loop).
    #[arg(long, default_value_t = 3)]
    blocking_episodes: usize,
    /// Output folder.
    #[arg(long, default_value = "runs/bench-hvts-vlm")]
    out: PathBuf,
    /// Which settings: `all`, `non-blocking` or `blocking` (the reference rows run every time).
    #[arg(long, default_value = "all", value_parser = ["all", "non-blocking", "blocking"])]
    settings: String,
    /// Passed by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

fn main() {
    let args = Args::parse();
    vadf::cli::init_logging("warn");
    let opts = VlmBenchOptions {
        episodes: args.episodes,
        blocking_episodes: args.blocking_episodes,
        settings: Setting::grid()
            .into_iter()
            .filter(|s| match args.settings.as_str() {
                "blocking" => s.blocking,
                "non-blocking" => !s.blocking,
                _ => true,
            })
            .collect(),
    };
    let double = Double(VlmTestDouble::start(Wire::OpenAi));
    let allow = vadf_runtime::AllowList::none();
    match hvts_vlm::bench_vlm(
        &args.config,
        &args.checkpoint,
        &opts,
        &args.out,
        &allow,
        &double,
    ) {
        Ok(b) => println!("{}", b.markdown()),
        Err(e) => {
            eprintln!("error: {}", vadf_runtime::error_chain(&e));
            std::process::exit(1);
        }
    }
}
