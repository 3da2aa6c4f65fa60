//! The [`RobotIo`] suite: a consistent spec; observations (and frames) of
//! the spec's sizes, finite; `reset(seed)` gives the same initial state
//! every time, also after an episode; `act` of a wrong-length or NaN action
//! is an error; `safe_stop` succeeds at any time, twice in a row included.
use super::{close, or_panic, ConformanceFailure, Report};
use crate::{Observation, RgbFrame, RobotIo, RobotSpec};

/// Largest difference between two initial states from the same seed (a
/// real arm homes to within its encoder resolution, not bit for bit).
pub const RESET_TOLERANCE: f32 = 1e-5;
const STEPS: usize = 3;

/// Checks `robot`, starting episodes with `seed`. It runs a few control
/// steps of a neutral action (mid-range, or 0 where a limit is infinite).
pub fn check(robot: &mut dyn RobotIo, seed: u64) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("robot");
    let spec = robot.spec().clone();
    if !spec_is_consistent(&mut r, &spec) {
        return r.finish();
    }
    r.call("safe_stop before the first reset", || robot.safe_stop());
    let Some(first) = r.call(&format!("reset({seed})"), || robot.reset(seed)) else {
        return r.finish();
    };
    observation(&mut r, &spec, &first, "reset");
    let neutral = neutral_action(&spec);
    let mut wrong = neutral.clone();
    wrong.push(0.0);
    r.rejects(
        &format!("act with {} values (action_dim + 1)", wrong.len()),
        || robot.act(&wrong),
    );
    let mut nan = neutral.clone();
    nan[0] = f32::NAN;
    r.rejects("act with a NaN value", || robot.act(&nan));
    for step in 0..STEPS {
        let Some(out) = r.call(&format!("act (step {step})"), || robot.act(&neutral)) else {
            break;
        };
        observation(&mut r, &spec, &out.observation, "act");
        r.expect(out.reward.is_finite(), || {
            format!("act returned reward {}", out.reward)
        });
        if out.done {
            break;
        }
    }
    r.call("safe_stop during an episode", || robot.safe_stop());
    r.call("safe_stop twice in a row", || robot.safe_stop());
    if let Some(again) = r.call(&format!("reset({seed}) after an episode"), || {
        robot.reset(seed)
    }) {
        r.expect(close(&again.state, &first.state, RESET_TOLERANCE), || {
            format!(
                "reset({seed}) gave {:?}, then {:?}: the same seed must give the same initial state",
                first.state, again.state
            )
        });
    }
    r.call("safe_stop at the end", || robot.safe_stop());
    r.finish()
}

/// [`check`], panicking with the failures.
pub fn assert_conforms(robot: &mut dyn RobotIo, seed: u64) {
    or_panic(check(robot, seed))
}

fn spec_is_consistent(r: &mut Report, s: &RobotSpec) -> bool {
    let dims = r.expect(s.state_dim >= 1 && s.action_dim >= 1, || {
        format!(
            "spec has state_dim {} and action_dim {}; both must be at least 1",
            s.state_dim, s.action_dim
        )
    });
    let limits = r.expect(
        s.action_low.len() == s.action_dim && s.action_high.len() == s.action_dim,
        || {
            format!(
                "spec has {} lower and {} upper action limits for action_dim {}",
                s.action_low.len(),
                s.action_high.len(),
                s.action_dim
            )
        },
    ) && r.expect(
        s.action_low
            .iter()
            .zip(&s.action_high)
            .all(|(l, h)| !l.is_nan() && !h.is_nan() && l <= h),
        || "spec has an action limit with low > high (or NaN)".into(),
    );
    r.expect(s.control_hz.is_finite() && s.control_hz > 0.0, || {
        format!("spec has control_hz {}", s.control_hz)
    });
    r.expect(s.max_steps >= 1, || "spec has max_steps 0".into());
    dims && limits
}

fn neutral_action(s: &RobotSpec) -> Vec<f32> {
    s.action_low
        .iter()
        .zip(&s.action_high)
        .map(|(&l, &h)| match (l.is_finite(), h.is_finite()) {
            (true, true) => (l + h) / 2.0,
            (true, false) => l.max(0.0),
            (false, true) => h.min(0.0),
            (false, false) => 0.0,
        })
        .collect()
}

fn observation(r: &mut Report, s: &RobotSpec, o: &Observation, from: &str) {
    r.expect(o.state.len() == s.state_dim, || {
        format!(
            "{from} returned a state of {} values; spec.state_dim is {}",
            o.state.len(),
            s.state_dim
        )
    });
    r.expect(o.state.iter().all(|x| x.is_finite()), || {
        format!("{from} returned a non-finite state {:?}", o.state)
    });
    if let Some(f) = &o.image {
        frame(r, s, f, &format!("the image {from} returned"));
    }
}

fn frame(r: &mut Report, s: &RobotSpec, f: &RgbFrame, what: &str) {
    let size = s.frame_size;
    r.expect(size == Some([f.height, f.width]), || {
        format!(
            "{what} is {}x{} (height x width), spec.frame_size is {size:?}",
            f.height, f.width
        )
    });
    r.expect(
        f.data.len() == f.width as usize * f.height as usize * 3,
        || {
            format!(
                "{what} has {} bytes for {}x{}x3",
                f.data.len(),
                f.width,
                f.height
            )
        },
    );
}
