//! The [`EpisodeSampler`] suite: `sample` before `init` and `init` without
//! windows are errors; `weights()` has one finite, non-negative entry per
//! episode; draws are episode indices and never an episode without windows;
//! two builds draw alike from equal generators; `save_state` → `load_state`
//! into a fresh build restores draws and weights, and a state saved for
//! another number of episodes is refused; bad feedback (as many timesteps or
//! losses as episodes but one, NaN losses, unknown episodes) is an error.
//! The timesteps fed back lie in `0..10`, so a sampler that range-checks
//! them against its K must be built with K ≥ 10.
use super::{close, or_panic, ConformanceFailure, Report};
use crate::rng::{seeded, Rng};
use crate::{EpisodeSampler, Result, TrainProgress};

/// Windows per episode the suite initialises with; episode 2 has none.
const WINDOWS: [usize; 4] = [3, 5, 0, 2];
const BATCH: usize = 16;
const STEPS: usize = 4;

/// Checks the samplers `build` makes; `build` is called for each fresh
/// sampler the suite needs.
pub fn check(
    build: impl Fn() -> Result<Box<dyn EpisodeSampler>>,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("episode sampler");
    misuse(&mut r, &build);
    let (Some(mut a), Some(mut b)) = (r.call("build", &build), r.call("second build", &build))
    else {
        return r.finish();
    };
    if r.call("init", || a.init(&WINDOWS)).is_none()
        || r.call("init (second build)", || b.init(&WINDOWS)).is_none()
    {
        return r.finish();
    }
    weights(&mut r, a.as_ref(), "after init");
    let da = r.call("sample", || a.sample(BATCH, &mut seeded(1)));
    let db = r.call("sample (second build)", || b.sample(BATCH, &mut seeded(1)));
    if let (Some(da), Some(db)) = (da, db) {
        draws(&mut r, &da);
        r.expect(da == db, || {
            format!("two builds drew {da:?} and {db:?} from equal generators")
        });
    }
    let mut rng = seeded(2);
    for step in 0..STEPS {
        train_step(&mut r, a.as_mut(), &mut rng, step);
    }
    weights(&mut r, a.as_ref(), "after updates");
    bad_feedback(&mut r, a.as_mut());
    round_trip(&mut r, a.as_mut(), &build);
    r.finish()
}

/// [`check`], panicking with the failures.
pub fn assert_conforms(build: impl Fn() -> Result<Box<dyn EpisodeSampler>>) {
    or_panic(check(build))
}

fn misuse(r: &mut Report, build: &impl Fn() -> Result<Box<dyn EpisodeSampler>>) {
    if let Some(mut s) = r.call("build", build) {
        r.rejects("sample before init", || s.sample(2, &mut seeded(0)));
    }
    if let Some(mut s) = r.call("build", build) {
        r.rejects("init with no episodes", || s.init(&[]));
    }
    if let Some(mut s) = r.call("build", build) {
        r.rejects("init where no episode has a window", || s.init(&[0, 0]));
    }
}

fn progress(step: usize) -> TrainProgress {
    TrainProgress {
        step,
        total_steps: 2 * STEPS,
    }
}

/// Timesteps for a batch: sample i at `i % 10`.
fn timesteps(n: usize) -> Vec<i64> {
    (0..n as i64).map(|i| i % 10).collect()
}

/// Synthetic losses that depend on the episode, so re-weighting samplers learn.
fn losses(eps: &[usize]) -> Vec<f32> {
    eps.iter().map(|&e| 0.1 + 0.05 * e as f32).collect()
}

/// `update` with [`timesteps`] and [`losses`] of `eps`.
fn feed(s: &mut dyn EpisodeSampler, eps: &[usize], step: usize) -> Result<()> {
    s.update(eps, &timesteps(eps.len()), &losses(eps), progress(step))
}

fn train_step(r: &mut Report, s: &mut dyn EpisodeSampler, rng: &mut Rng, step: usize) {
    if let Some(eps) = r.call(&format!("sample (step {step})"), || s.sample(BATCH, rng)) {
        draws(r, &eps);
        r.call(&format!("update (step {step})"), || feed(s, &eps, step));
    }
}

fn weights(r: &mut Report, s: &dyn EpisodeSampler, when: &str) {
    let w = s.weights();
    r.expect(w.len() == WINDOWS.len(), || {
        format!(
            "weights() {when} has {} entries for {} episodes",
            w.len(),
            WINDOWS.len()
        )
    });
    r.expect(w.iter().all(|x| x.is_finite() && *x >= 0.0), || {
        format!("weights() {when} = {w:?} has a negative or non-finite entry")
    });
}

fn draws(r: &mut Report, eps: &[usize]) {
    r.expect(eps.len() == BATCH, || {
        format!("sample({BATCH}) returned {} episodes", eps.len())
    });
    r.expect(
        eps.iter().all(|&e| e < WINDOWS.len() && WINDOWS[e] > 0),
        || format!("sample drew {eps:?}; with windows {WINDOWS:?} only episodes 0, 1 and 3 can be drawn"),
    );
}

fn bad_feedback(r: &mut Report, s: &mut dyn EpisodeSampler) {
    let p = progress(STEPS);
    let ts = timesteps(3);
    r.rejects("update with 2 losses for 3 episodes", || {
        s.update(&[0, 1, 3], &ts, &[0.1, 0.2], p)
    });
    r.rejects("update with 2 timesteps for 3 episodes", || {
        s.update(&[0, 1, 3], &ts[..2], &[0.1, 0.2, 0.3], p)
    });
    r.rejects("update with a NaN loss", || {
        s.update(&[0, 1, 3], &ts, &[0.1, f32::NAN, 0.2], p)
    });
    r.rejects(
        &format!("update with episode {} (unknown)", WINDOWS.len()),
        || s.update(&[0, 1, WINDOWS.len()], &ts, &[0.1, 0.2, 0.3], p),
    );
}

fn round_trip(
    r: &mut Report,
    a: &mut dyn EpisodeSampler,
    build: &impl Fn() -> Result<Box<dyn EpisodeSampler>>,
) {
    let Some(state) = r.call("save_state", || a.save_state()) else {
        return;
    };
    if let Some(mut other) = r.call("build", build) {
        if r.call("init with 2 episodes", || other.init(&WINDOWS[..2]))
            .is_some()
        {
            r.rejects("load_state of a state saved for 4 episodes into 2", || {
                other.load_state(&state)
            });
        }
    }
    let Some(mut c) = r.call("build", build) else {
        return;
    };
    if r.call("init (restored sampler)", || c.init(&WINDOWS))
        .is_none()
        || r.call("load_state of save_state's output", || c.load_state(&state))
            .is_none()
    {
        return;
    }
    let (mut ra, mut rc) = (seeded(3), seeded(3));
    for step in STEPS..STEPS + 2 {
        r.expect(close(&a.weights(), &c.weights(), 1e-6), || {
            format!("after load_state the weights differ from the saved sampler's (step {step})")
        });
        let ea = r.call("sample (saved sampler)", || a.sample(BATCH, &mut ra));
        let ec = r.call("sample (restored sampler)", || c.sample(BATCH, &mut rc));
        let (Some(ea), Some(ec)) = (ea, ec) else {
            return;
        };
        if !r.expect(ea == ec, || {
            format!("after load_state the restored sampler drew {ec:?}, the saved one {ea:?}: load_state does not restore the state")
        }) {
            return;
        }
        r.call("update (saved sampler)", || feed(a, &ea, step));
        r.call("update (restored sampler)", || feed(c.as_mut(), &ec, step));
    }
    r.expect(close(&a.weights(), &c.weights(), 1e-6), || {
        "after load_state and equal updates the weights differ".into()
    });
}
