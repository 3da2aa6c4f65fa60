//! `[eval] batch = N`: N episodes side by side in one thread, their chunks
//! denoised together. Each slot has its own robot, scheduler and noise (the
//! RNG of its episode's seed, as a worker would seed it); whenever every
//! running episode has executed its chunk, all of them plan and the policy
//! denoises their next chunks in one batched call
//! ([`Policy::predict_chunks`]). A finished episode's slot takes the next
//! seed. Every robot is safe-stopped at its episode's end, and all running
//! ones on an error.
use std::time::Instant;

use vadf_api::rng::Rng;
use vadf_api::{RobotIo, Scheduler};

use super::{EvalRun, ResolvedVariant};
use crate::error::Result;
use crate::policy::Policy;
use crate::rollout::{caught, EpisodeRecord, EpisodeRun};

/// One running episode.
struct Slot {
    run: EpisodeRun,
    /// Its position in the episodes run.
    episode: usize,
    rng: Rng,
}

impl EvalRun<'_> {
    /// The `episodes` (indices from the first seed) of one variant,
    /// `robots.len()` at a time; records in the order of `episodes`.
    pub(super) fn run_batched(
        &self,
        v: &ResolvedVariant,
        robots: &mut [Box<dyn RobotIo>],
        episodes: &[usize],
        on_episode: &(dyn Fn(&EpisodeRecord) + Sync),
    ) -> Result<Vec<EpisodeRecord>> {
        let policy = self.policy(v)?;
        let mut batch = Batch {
            policy: &policy,
            episodes,
            schedulers: robots
                .iter()
                .map(|_| self.scheduler(v))
                .collect::<Result<Vec<_>>>()?,
            slots: robots.iter().map(|_| None).collect(),
            records: vec![None; episodes.len()],
        };
        let result = batch.drive(self, robots, on_episode);
        if result.is_err() {
            for (robot, slot) in robots.iter_mut().zip(&batch.slots) {
                if slot.is_some() {
                    if let Err(e) = caught("`safe_stop`", || robot.safe_stop()) {
                        tracing::error!(error = %e, "safe stop failed after an evaluation error");
                    }
                }
            }
        }
        result?;
        Ok(batch.records.into_iter().flatten().collect())
    }
}

/// The episodes of one batched run and their state.
struct Batch<'a> {
    policy: &'a Policy,
    /// Episode indices (from the first seed), in the order they start.
    episodes: &'a [usize],
    /// One per robot.
    schedulers: Vec<Box<dyn Scheduler>>,
    /// The episode running on each robot.
    slots: Vec<Option<Slot>>,
    /// Finished episodes, by position in `episodes`.
    records: Vec<Option<EpisodeRecord>>,
}

impl Batch<'_> {
    /// Runs every episode: a round plans each running episode (starting the
    /// next one on a robot whose episode ended), denoises all their chunks in
    /// one call and executes each.
    fn drive(
        &mut self,
        eval: &EvalRun,
        robots: &mut [Box<dyn RobotIo>],
        on_episode: &(dyn Fn(&EpisodeRecord) + Sync),
    ) -> Result<()> {
        let Batch {
            policy,
            episodes,
            schedulers,
            slots,
            records,
        } = self;
        let n_obs = policy.dims().n_obs_steps;
        let mut next = 0;
        loop {
            let mut active = Vec::new();
            let mut budgets = Vec::new();
            for (i, slot) in slots.iter_mut().enumerate() {
                let (robot, scheduler) = (robots[i].as_mut(), schedulers[i].as_mut());
                loop {
                    if slot.is_none() {
                        if next == episodes.len() {
                            break;
                        }
                        let seed = eval.opts.first_seed + episodes[next] as u64;
                        *slot = Some(Slot {
                            run: EpisodeRun::start(
                                robot,
                                scheduler,
                                seed,
                                eval.opts.max_steps,
                                n_obs,
                            )?,
                            episode: next,
                            rng: eval.episode_rng(seed),
                        });
                        next += 1;
                    }
                    let s = slot.as_mut().expect("filled above");
                    if let Some(b) = s.run.plan(scheduler)? {
                        active.push(i);
                        budgets.push(b);
                        break;
                    }
                    let done = slot.take().expect("planned above");
                    caught("`safe_stop`", || robot.safe_stop())?;
                    let rec = done.run.finish();
                    on_episode(&rec);
                    records[done.episode] = Some(rec);
                }
            }
            if active.is_empty() {
                return Ok(());
            }
            let windows: Vec<Vec<vadf_api::Observation>> = active
                .iter()
                .map(|&i| slots[i].as_ref().expect("active").run.window())
                .collect();
            let histories: Vec<&[vadf_api::Observation]> =
                windows.iter().map(Vec::as_slice).collect();
            let mut rngs: Vec<&mut Rng> = slots
                .iter_mut()
                .enumerate()
                .filter(|(i, _)| active.contains(i))
                .map(|(_, s)| &mut s.as_mut().expect("active").rng)
                .collect();
            let t0 = Instant::now();
            let chunks = caught("the policy in `predict`", || {
                policy.predict_chunks(&histories, &budgets, &mut rngs, eval.opts.grouping)
            })?;
            let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
            for (&i, chunk) in active.iter().zip(&chunks) {
                let s = slots[i].as_mut().expect("active");
                s.run.execute(
                    robots[i].as_mut(),
                    schedulers[i].as_mut(),
                    chunk,
                    latency_ms,
                )?;
            }
        }
    }
}
