//! A point mass on a line, correct and with one flaw at a time.
use std::sync::atomic::{AtomicU64, Ordering};

use vadf_api::testing::conformance::{robot::check, ConformanceFailure};
use vadf_api::testing::fixtures::frame;
use vadf_api::{Observation, Result, RobotIo, RobotSpec, StepOutcome, VadfError};

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    UnseededReset,
    LongState,
    AcceptsNan,
    StopFailsBeforeReset,
    FrameSizeLies,
    ShortLimits,
}

struct Point {
    spec: RobotSpec,
    x: [f32; 2],
    started: bool,
    flaw: Option<Flaw>,
}

static RESETS: AtomicU64 = AtomicU64::new(0);

fn point(flaw: Option<Flaw>) -> Point {
    Point {
        spec: RobotSpec {
            name: "point".into(),
            state_dim: 2,
            action_dim: 1,
            control_hz: 10.0,
            action_low: if flaw == Some(Flaw::ShortLimits) {
                vec![]
            } else {
                vec![-1.0]
            },
            action_high: vec![1.0],
            max_steps: 20,
            frame_size: Some([4, 6]),
            physical: false,
        },
        x: [0.0; 2],
        started: false,
        flaw,
    }
}

impl Point {
    fn has(&self, f: Flaw) -> bool {
        self.flaw == Some(f)
    }

    fn obs(&self) -> Observation {
        let mut state = self.x.to_vec();
        if self.has(Flaw::LongState) {
            state.push(0.0);
        }
        let w = if self.has(Flaw::FrameSizeLies) { 5 } else { 6 };
        Observation {
            state,
            image: Some(frame(w, 4, 9)),
            points: None,
        }
    }
}

impl RobotIo for Point {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        let s = if self.has(Flaw::UnseededReset) {
            RESETS.fetch_add(1, Ordering::Relaxed)
        } else {
            seed
        };
        self.x = [(s % 7) as f32 / 7.0, 0.0];
        self.started = true;
        Ok(self.obs())
    }

    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        if action.len() != 1 {
            return Err(VadfError::shape(
                "action",
                "1 value",
                format!("{}", action.len()),
            ));
        }
        if !self.has(Flaw::AcceptsNan) && !action[0].is_finite() {
            return Err(VadfError::invalid("action", "not finite"));
        }
        self.x = [self.x[0] + 0.1 * self.x[1], self.x[1] + 0.1 * action[0]];
        Ok(StepOutcome {
            observation: self.obs(),
            reward: 0.0,
            done: false,
            success: false,
            true_stage: None,
        })
    }

    fn safe_stop(&mut self) -> Result<()> {
        if self.has(Flaw::StopFailsBeforeReset) && !self.started {
            return Err(VadfError::invalid("safe_stop", "not started"));
        }
        self.x[1] = 0.0;
        Ok(())
    }
}

fn run(flaw: Option<Flaw>) -> std::result::Result<(), ConformanceFailure> {
    check(&mut point(flaw), 3)
}

suite_cases! {
    |f| run(f);
    // a reset ignoring its seed fails
    Flaw::UnseededReset => "the same seed must give the same initial state",
    // a state longer than the spec fails
    Flaw::LongState => "spec.state_dim is 2",
    // accepting a nan action fails
    Flaw::AcceptsNan => "act with a NaN value was accepted",
    // a safe stop failing before reset fails
    Flaw::StopFailsBeforeReset => "safe_stop before the first reset failed",
    // a frame of another size than the spec fails
    Flaw::FrameSizeLies => "spec.frame_size is Some([4, 6])",
    // limits of the wrong length fail
    Flaw::ShortLimits => "0 lower and 1 upper action limits",
}
