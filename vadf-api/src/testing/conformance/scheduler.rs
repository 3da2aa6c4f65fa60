//! The [`Scheduler`] suite, driven as the rollout drives it (`reset`,
//! `observe` of every control step, `plan` at every chunk start): every
//! budget executes 1 to `horizon - n_obs_steps + 1` actions with at least
//! one denoising step, and a second episode with the same seed and
//! observations gets the same plans.
use super::{or_panic, ConformanceFailure, Report};
use crate::{ChunkPlan, Observation, PolicyDims, Scheduler};

/// Checks `scheduler` for a policy of `dims` over an episode made of
/// `observations` (one per control step, the first from `reset`). A
/// scheduler whose plans depend on wall-clock time (e.g. an oracle
/// answering in the background) is checked in its deterministic setting.
pub fn check(
    scheduler: &mut dyn Scheduler,
    dims: &PolicyDims,
    observations: &[Observation],
    seed: u64,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("scheduler");
    if !r.expect(!observations.is_empty(), || {
        "the suite needs at least one observation".into()
    }) {
        return r.finish();
    }
    let Some(first) = episode(&mut r, scheduler, dims, observations, seed) else {
        return r.finish();
    };
    if let Some(second) = episode(&mut r, scheduler, dims, observations, seed) {
        r.expect(first == second, || {
            format!(
                "two episodes with seed {seed} and the same observations got different plans:\n{first:?}\n{second:?}"
            )
        });
    }
    r.finish()
}

/// [`check`], panicking with the failures.
pub fn assert_conforms(
    scheduler: &mut dyn Scheduler,
    dims: &PolicyDims,
    observations: &[Observation],
    seed: u64,
) {
    or_panic(check(scheduler, dims, observations, seed))
}

/// One episode; the plans, or `None` when a call failed.
fn episode(
    r: &mut Report,
    s: &mut dyn Scheduler,
    dims: &PolicyDims,
    obs: &[Observation],
    seed: u64,
) -> Option<Vec<ChunkPlan>> {
    r.call(&format!("reset({seed})"), || s.reset(seed))?;
    r.call("observe(0)", || s.observe(0, &obs[0]))?;
    let max_a = dims.max_action_steps();
    let mut plans = Vec::new();
    let mut step = 0;
    while step + 1 < obs.len() {
        let plan = r.call(&format!("plan({step})"), || s.plan(step))?;
        let b = plan.budget;
        if !r.expect(
            (1..=max_a).contains(&b.n_action_steps) && b.n_denoise_steps >= 1,
            || {
                format!(
                    "plan({step}) gave N_a = {}, N_d = {}; a chunk executes 1 ..= {max_a} actions \
                     (horizon - n_obs_steps + 1) with at least one denoising step",
                    b.n_action_steps, b.n_denoise_steps
                )
            },
        ) {
            return None;
        }
        for _ in 0..b.n_action_steps {
            step += 1;
            if step == obs.len() {
                break;
            }
            r.call(&format!("observe({step})"), || s.observe(step, &obs[step]))?;
        }
        plans.push(plan);
    }
    Some(plans)
}
