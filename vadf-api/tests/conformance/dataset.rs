//! A dataset of synthetic episodes, correct and with one flaw at a time.
use std::sync::atomic::{AtomicU64, Ordering};

use vadf_api::testing::conformance::{dataset::check, ConformanceFailure};
use vadf_api::testing::fixtures::episodes;
use vadf_api::{Dataset, DemoTrace, EpisodeBuffer, Result};

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    WrongEpisodeEnds,
    NanState,
    ShortDemo,
    ChangesBetweenLoads,
}

struct Synthetic(Option<Flaw>);

static LOADS: AtomicU64 = AtomicU64::new(0);

impl Dataset for Synthetic {
    fn describe(&self) -> String {
        "synthetic: 3 episodes".into()
    }

    fn load(&self) -> Result<EpisodeBuffer> {
        let mut b = episodes(3, 2, &[4, 6, 5], Some([2, 3]));
        match self.0 {
            Some(Flaw::WrongEpisodeEnds) => b.episode_ends[2] += 1,
            Some(Flaw::NanState) => b.state[4] = f32::NAN,
            Some(Flaw::ChangesBetweenLoads) => {
                b.action[0] = LOADS.fetch_add(1, Ordering::Relaxed) as f32
            }
            _ => {}
        }
        Ok(b)
    }

    fn demo(&self, buffer: &EpisodeBuffer, episode: usize) -> DemoTrace {
        let r = buffer.episode_range(episode);
        let end = if self.0 == Some(Flaw::ShortDemo) {
            r.end - 1
        } else {
            r.end
        };
        DemoTrace {
            frames: buffer
                .frames
                .as_ref()
                .map(|f| f[r.start..end].to_vec())
                .unwrap_or_default(),
            states: (r.start..end)
                .map(|t| buffer.state_row(t).to_vec())
                .collect(),
            actions: (r.start..end)
                .map(|t| buffer.action_row(t).to_vec())
                .collect(),
        }
    }
}

fn run(flaw: Option<Flaw>) -> std::result::Result<(), ConformanceFailure> {
    check(&Synthetic(flaw))
}

suite_cases! {
    |f| run(f);
    // episode ends disagreeing with the arrays fail
    Flaw::WrongEpisodeEnds => "validate() of the loaded buffer failed",
    // a nan state fails
    Flaw::NanState => "a state value is not finite",
    // a demo shorter than its episode fails
    Flaw::ShortDemo => "episode 0 has 4 steps",
    // loads that differ fail
    Flaw::ChangesBetweenLoads => "two loads gave different buffers",
}
