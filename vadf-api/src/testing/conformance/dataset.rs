//! The [`Dataset`] suite: `load` gives a buffer that passes
//! [`EpisodeBuffer::validate`], with at least one episode, finite states and
//! actions and whole frames of one size; loading twice gives the same
//! buffer; `demo` of every episode has one state, action (and frame, when
//! the data has frames) per step, equal to the buffer's rows.
use super::{or_panic, ConformanceFailure, Report};
use crate::{Dataset, EpisodeBuffer};

/// Checks `dataset`.
pub fn check(dataset: &dyn Dataset) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("dataset");
    r.expect(!dataset.describe().trim().is_empty(), || {
        "describe() is empty; say where the data comes from".into()
    });
    let Some(b) = r.call("load", || dataset.load()) else {
        return r.finish();
    };
    if r.call("validate() of the loaded buffer", || b.validate())
        .is_some()
    {
        contents(&mut r, &b);
        demos(&mut r, dataset, &b);
    }
    if let Some(again) = r.call("second load", || dataset.load()) {
        r.expect(again == b, || "two loads gave different buffers".into());
    }
    r.finish()
}

/// [`check`], panicking with the failures.
pub fn assert_conforms(dataset: &dyn Dataset) {
    or_panic(check(dataset))
}

fn contents(r: &mut Report, b: &EpisodeBuffer) {
    r.expect(b.n_episodes() >= 1, || "the buffer has no episodes".into());
    r.expect(b.state_dim >= 1 && b.action_dim >= 1, || {
        format!(
            "state_dim {} and action_dim {}; both must be at least 1",
            b.state_dim, b.action_dim
        )
    });
    r.expect(b.state.iter().all(|x| x.is_finite()), || {
        "a state value is not finite (normalisers and training need finite data)".into()
    });
    r.expect(b.action.iter().all(|x| x.is_finite()), || {
        "an action value is not finite (normalisers and training need finite data)".into()
    });
    if let Some(first) = b.frames.as_ref().and_then(|f| f.first()) {
        let whole = |x: &crate::RgbFrame| {
            (x.width, x.height) == (first.width, first.height)
                && x.data.len() == x.width as usize * x.height as usize * 3
        };
        r.expect(b.frames.iter().flatten().all(whole), || {
            format!(
                "frames are not all whole {}x{} RGB images",
                first.width, first.height
            )
        });
    }
}

fn demos(r: &mut Report, d: &dyn Dataset, b: &EpisodeBuffer) {
    for e in 0..b.n_episodes() {
        let range = b.episode_range(e);
        let Some(demo) = r.call(&format!("demo({e})"), || Ok(d.demo(b, e))) else {
            continue;
        };
        let n = range.len();
        let frames = if b.frames.is_some() { n } else { 0 };
        let rows_match = demo.states.len() == n
            && demo.actions.len() == n
            && range
                .clone()
                .zip(&demo.states)
                .all(|(t, s)| s == b.state_row(t))
            && range
                .clone()
                .zip(&demo.actions)
                .all(|(t, a)| a == b.action_row(t));
        r.expect(rows_match && demo.frames.len() == frames, || {
            format!(
                "demo({e}) has {} states, {} actions, {} frames; episode {e} has {n} steps \
                 (and {frames} frames), and the demo's rows must be the buffer's",
                demo.states.len(),
                demo.actions.len(),
                demo.frames.len()
            )
        });
    }
}
