//! A scheduler choosing the budget from the newest state, correct and with
//! one flaw at a time.
use vadf_api::testing::conformance::{scheduler::check, ConformanceFailure};
use vadf_api::testing::fixtures::{dims, observation};
use vadf_api::{Budget, ChunkPlan, Observation, Result, Scheduler};

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    TooManyActions,
    NoDenoising,
    ResetKeepsHistory,
}

struct ByState {
    last: f32,
    episodes: usize,
    flaw: Option<Flaw>,
}

impl Scheduler for ByState {
    fn reset(&mut self, _seed: u64) -> Result<()> {
        self.episodes += 1;
        if self.flaw != Some(Flaw::ResetKeepsHistory) {
            self.episodes = 1;
        }
        self.last = 0.0;
        Ok(())
    }

    fn observe(&mut self, _step: usize, obs: &Observation) -> Result<()> {
        self.last = obs.state[0];
        Ok(())
    }

    fn plan(&mut self, _step: usize) -> Result<ChunkPlan> {
        let a = match self.flaw {
            Some(Flaw::TooManyActions) => 40,
            _ if self.last > 0.0 => 2,
            _ => 3,
        };
        let d = if self.flaw == Some(Flaw::NoDenoising) {
            0
        } else {
            10 * self.episodes
        };
        Ok(ChunkPlan {
            budget: Budget {
                n_action_steps: a,
                n_denoise_steps: d,
            },
            stage: None,
            note: None,
        })
    }
}

fn run(flaw: Option<Flaw>) -> std::result::Result<(), ConformanceFailure> {
    let obs: Vec<Observation> = (0..12).map(|i| observation(2, None, i)).collect();
    let mut s = ByState {
        last: 0.0,
        episodes: 0,
        flaw,
    };
    check(&mut s, &dims(2, 2, 8), &obs, 5)
}

suite_cases! {
    |f| run(f);
    // a chunk longer than the horizon allows fails
    Flaw::TooManyActions => "N_a = 40",
    // zero denoising steps fail
    Flaw::NoDenoising => "at least one denoising step",
    // a reset that keeps the last episode fails
    Flaw::ResetKeepsHistory => "got different plans",
}
