//! The `vadf` command line (`-v`/`-q`: log level). Errors and panics alike end in one `error:` line
//! and exit status 1; `VADF_LOG=debug` adds a panic's location and backtrace.
use std::panic::{catch_unwind, AssertUnwindSafe, PanicHookInfo};
use std::process::ExitCode;

use clap::Parser;
use vadf::cli::Cli;
use vadf::error_chain;

/// Test-only: set, every subcommand panics once its arguments are parsed
/// (the CLI tests check what a panic looks like to the user; none is
/// reachable from input on purpose).
const TEST_PANIC: &str = "VADF_TEST_PANIC";

fn main() -> ExitCode {
    let cli = Cli::parse();
    vadf::cli::init_logging(cli.log_level());
    std::panic::set_hook(Box::new(debug_panic_hook));
    let run = || {
        if std::env::var_os(TEST_PANIC).is_some() {
            panic!("{TEST_PANIC} is set");
        }
        cli.run()
    };
    match catch_unwind(AssertUnwindSafe(run)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
        Err(payload) => {
            eprintln!(
                "error: internal error (a bug in vadf or one of its plugins): {}; rerun with VADF_LOG=debug for where it happened, and please report it",
                vadf_api::error::panic_message(&*payload)
            );
            ExitCode::FAILURE
        }
    }
}

/// Prints where a panic happened, with a backtrace, under `VADF_LOG=debug`
/// only; the message itself reaches the user as an error (`main`, or the
/// code that caught the panic).
fn debug_panic_hook(info: &PanicHookInfo) {
    if tracing::enabled!(tracing::Level::DEBUG) {
        let thread = std::thread::current();
        let location = info
            .location()
            .map(|l| l.to_string())
            .unwrap_or_else(|| "an unknown location".into());
        eprintln!(
            "panic in thread `{}` at {location}: {}\n{}",
            thread.name().unwrap_or("<unnamed>"),
            vadf_api::error::panic_message(info.payload()),
            std::backtrace::Backtrace::force_capture()
        );
    }
}
