//! The [`TimestepSampler`] suite: `distribution()` has K finite,
//! non-negative entries summing to 1, also after updates; draws lie in
//! `[0, K)`; loss weights are one positive finite value per timestep; two
//! builds draw alike from equal generators; `save_state` → `load_state` into
//! a fresh build restores the draws and the distribution; bad feedback
//! (wrong lengths, NaN losses, timesteps outside `[0, K)`) and a foreign
//! state are errors.
use super::{close, or_panic, ConformanceFailure, Report};
use crate::rng::seeded;
use crate::{ComponentState, Result, TimestepSampler, TrainProgress};

const BATCH: usize = 8;
const STEPS: usize = 4;

/// Checks the samplers `build` makes, for `num_train_timesteps` K (the
/// noise scheduler's). `build` is called three times.
pub fn check(
    num_train_timesteps: usize,
    build: impl Fn() -> Result<Box<dyn TimestepSampler>>,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("timestep sampler");
    let k = num_train_timesteps;
    if let (Some(mut a), Some(mut b)) = (r.call("build", &build), r.call("second build", &build)) {
        distribution(&mut r, a.as_ref(), k, "a fresh sampler");
        let (da, db) = (
            r.call("sample", || a.sample(BATCH, &mut seeded(1))),
            r.call("sample (second build)", || b.sample(BATCH, &mut seeded(1))),
        );
        if let (Some(da), Some(db)) = (da, db) {
            draws(&mut r, a.as_ref(), &da, k);
            r.expect(da == db, || {
                format!("two builds drew {da:?} and {db:?} from equal generators")
            });
        }
        let mut rng = seeded(2);
        for step in 0..STEPS {
            train_step(&mut r, a.as_mut(), &mut rng, step);
        }
        distribution(&mut r, a.as_ref(), k, "after updates");
        bad_feedback(&mut r, a.as_mut(), k);
        round_trip(&mut r, a.as_mut(), &build);
    }
    r.finish()
}

/// [`check`], panicking with the failures.
pub fn assert_conforms(
    num_train_timesteps: usize,
    build: impl Fn() -> Result<Box<dyn TimestepSampler>>,
) {
    or_panic(check(num_train_timesteps, build))
}

fn progress(step: usize) -> TrainProgress {
    TrainProgress {
        step,
        total_steps: 2 * STEPS,
    }
}

/// Synthetic losses that depend on the timestep, so learning samplers learn.
fn losses(ts: &[i64]) -> Vec<f32> {
    ts.iter().map(|&t| 0.1 + 0.01 * t as f32).collect()
}

fn train_step(r: &mut Report, s: &mut dyn TimestepSampler, rng: &mut crate::rng::Rng, step: usize) {
    if let Some(ts) = r.call(&format!("sample (step {step})"), || s.sample(BATCH, rng)) {
        r.call(&format!("update (step {step})"), || {
            s.update(&ts, &losses(&ts), progress(step))
        });
    }
}

fn distribution(r: &mut Report, s: &dyn TimestepSampler, k: usize, when: &str) {
    let p = s.distribution();
    if !r.expect(p.len() == k, || {
        format!(
            "distribution() of {when} has {} entries; it needs one per training timestep ({k})",
            p.len()
        )
    }) {
        return;
    }
    r.expect(p.iter().all(|x| x.is_finite() && *x >= 0.0), || {
        format!("distribution() of {when} has a negative or non-finite entry")
    });
    let sum: f64 = p.iter().map(|&x| x as f64).sum();
    r.expect((sum - 1.0).abs() < 1e-3, || {
        format!("distribution() of {when} sums to {sum}, not 1")
    });
}

fn draws(r: &mut Report, s: &dyn TimestepSampler, ts: &[i64], k: usize) {
    r.expect(ts.len() == BATCH, || {
        format!("sample({BATCH}) returned {} timesteps", ts.len())
    });
    r.expect(ts.iter().all(|&t| t >= 0 && (t as usize) < k), || {
        format!("sample drew {ts:?}, outside the training timesteps 0..{k}")
    });
    let w = s.loss_weights(ts);
    r.expect(
        w.len() == ts.len() && w.iter().all(|x| x.is_finite() && *x > 0.0),
        || {
            format!(
                "loss_weights of {} timesteps returned {w:?}; one positive finite weight each",
                ts.len()
            )
        },
    );
}

fn bad_feedback(r: &mut Report, s: &mut dyn TimestepSampler, k: usize) {
    let ts: Vec<i64> = vec![0, 1, 2];
    let p = progress(STEPS);
    r.rejects("update with 2 losses for 3 timesteps", || {
        s.update(&ts, &[0.1, 0.2], p)
    });
    r.rejects("update with a NaN loss", || {
        s.update(&ts, &[0.1, f32::NAN, 0.2], p)
    });
    r.rejects(&format!("update with timestep {k} (K)"), || {
        s.update(&[0, 1, k as i64], &[0.1, 0.2, 0.3], p)
    });
    r.rejects("update with timestep -1", || {
        s.update(&[0, -1, 2], &[0.1, 0.2, 0.3], p)
    });
}

fn round_trip(
    r: &mut Report,
    a: &mut dyn TimestepSampler,
    build: &impl Fn() -> Result<Box<dyn TimestepSampler>>,
) {
    let Some(state) = r.call("save_state", || a.save_state()) else {
        return;
    };
    let Some(mut c) = r.call("third build", build) else {
        return;
    };
    r.rejects("load_state of an empty state", || {
        c.load_state(&ComponentState::default())
    });
    if r.call("load_state of save_state's output", || c.load_state(&state))
        .is_none()
    {
        return;
    }
    let (mut ra, mut rc) = (seeded(3), seeded(3));
    for step in STEPS..STEPS + 2 {
        r.expect(close(&a.distribution(), &c.distribution(), 1e-6), || {
            format!(
                "after load_state the distribution differs from the saved sampler's (step {step})"
            )
        });
        let ta = r.call("sample (saved sampler)", || a.sample(BATCH, &mut ra));
        let tc = r.call("sample (restored sampler)", || c.sample(BATCH, &mut rc));
        let (Some(ta), Some(tc)) = (ta, tc) else {
            return;
        };
        if !r.expect(ta == tc, || {
            format!("after load_state the restored sampler drew {tc:?}, the saved one {ta:?}: load_state does not restore the state")
        }) {
            return;
        }
        r.call("update (saved sampler)", || {
            a.update(&ta, &losses(&ta), progress(step))
        });
        r.call("update (restored sampler)", || {
            c.update(&tc, &losses(&tc), progress(step))
        });
    }
    r.expect(close(&a.distribution(), &c.distribution(), 1e-6), || {
        "after load_state and equal updates the distributions differ: load_state does not restore the learning state".into()
    });
}
