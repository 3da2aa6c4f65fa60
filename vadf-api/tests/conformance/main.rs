//! Each conformance suite passes a small correct plugin and fails each
//! deliberately broken variant of it, naming what is wrong.
use vadf_api::testing::conformance::ConformanceFailure;

/// A suite's self-test: the correct plugin passes, and each broken variant
/// fails with a failure that mentions its text. `$run` maps `Option<Flaw>`
/// (`None`: the correct plugin) to the suite's result.
macro_rules! suite_cases {
    ($run:expr; $($flaw:expr => $text:expr),+ $(,)?) => {
        #[test]
        fn the_correct_plugin_passes() {
            $crate::passes(($run)(None));
        }

        #[test]
        fn each_broken_variant_fails_naming_its_flaw() {
            for (flaw, text) in [$(($flaw, $text)),+] {
                $crate::fails_with(($run)(Some(flaw)), text);
            }
        }
    };
}

mod dataset;
mod denoiser;
mod episode_sampler;
mod noise_scheduler;
mod robot;
mod scheduler;
mod stage_oracle;
mod timestep_sampler;

/// Asserts that a suite failed and that some failure mentions `text`.
#[track_caller]
pub fn fails_with(r: Result<(), ConformanceFailure>, text: &str) {
    match r {
        Ok(()) => panic!("the suite passed; expected a failure mentioning {text:?}"),
        Err(f) => assert!(f.mentions(text), "no failure mentions {text:?}:\n{f}"),
    }
}

/// Asserts that a suite passed, printing its failures otherwise.
#[track_caller]
pub fn passes(r: Result<(), ConformanceFailure>) {
    if let Err(f) = r {
        panic!("{f}");
    }
}
