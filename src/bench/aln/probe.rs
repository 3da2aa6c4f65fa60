//! The timing probe: sampler wrappers that record, per optimiser step, the
//! wall time from the timestep sampler's `sample` (the first thing a step
//! does) to the end of the episode sampler's `update` (the last), and the
//! time spent inside the two samplers. Validation and logging fall outside.
use std::sync::{Arc, Mutex};
use std::time::Instant;

use vadf_api::rng::Rng;
use vadf_api::{ComponentState, EpisodeSampler, Result, TimestepSampler, TrainProgress};

/// Per-step times recorded by [`TimedTimesteps`] / [`TimedEpisodes`].
#[derive(Debug, Default, Clone)]
pub struct StepProbe {
    start: Option<Instant>,
    sampler_s: f64,
    /// Wall time of each training step, ms (timestep `sample` → episode `update` done).
    pub step_ms: Vec<f64>,
    /// Time spent inside the two samplers in each step, ms.
    pub sampler_ms: Vec<f64>,
}

/// The probe both wrappers of a run share.
pub type Probe = Arc<Mutex<StepProbe>>;

fn timed<T>(probe: &Probe, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let r = f();
    let dt = t0.elapsed().as_secs_f64();
    if let Ok(mut p) = probe.lock() {
        p.sampler_s += dt;
    }
    r
}

/// A timestep sampler that times its inner one; `sample` marks a step's start.
pub struct TimedTimesteps {
    /// The wrapped sampler.
    pub inner: Box<dyn TimestepSampler>,
    /// Where the times go.
    pub probe: Probe,
}

impl TimestepSampler for TimedTimesteps {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        if let Ok(mut p) = self.probe.lock() {
            p.start = Some(Instant::now());
            p.sampler_s = 0.0;
        }
        timed(&self.probe, || self.inner.sample(batch_size, rng))
    }
    fn loss_weights(&self, ts: &[i64]) -> Vec<f32> {
        timed(&self.probe, || self.inner.loss_weights(ts))
    }
    fn update(&mut self, ts: &[i64], losses: &[f32], progress: TrainProgress) -> Result<()> {
        timed(&self.probe, || self.inner.update(ts, losses, progress))
    }
    fn distribution(&self) -> Vec<f32> {
        self.inner.distribution()
    }
    fn save_state(&self) -> Result<ComponentState> {
        self.inner.save_state()
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        self.inner.load_state(state)
    }
}

/// An episode sampler that times its inner one; the end of `update` closes a step.
pub struct TimedEpisodes {
    /// The wrapped sampler.
    pub inner: Box<dyn EpisodeSampler>,
    /// Where the times go.
    pub probe: Probe,
}

impl EpisodeSampler for TimedEpisodes {
    fn init(&mut self, windows_per_episode: &[usize]) -> Result<()> {
        self.inner.init(windows_per_episode)
    }
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<usize>> {
        timed(&self.probe, || self.inner.sample(batch_size, rng))
    }
    fn update(
        &mut self,
        eps: &[usize],
        ts: &[i64],
        losses: &[f32],
        progress: TrainProgress,
    ) -> Result<()> {
        let r = timed(&self.probe, || self.inner.update(eps, ts, losses, progress));
        if let Ok(mut p) = self.probe.lock() {
            if let Some(t0) = p.start.take() {
                let step = t0.elapsed().as_secs_f64() * 1e3;
                let s = p.sampler_s * 1e3;
                p.step_ms.push(step);
                p.sampler_ms.push(s);
            }
        }
        r
    }
    fn weights(&self) -> Vec<f32> {
        self.inner.weights()
    }
    fn save_state(&self) -> Result<ComponentState> {
        self.inner.save_state()
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        self.inner.load_state(state)
    }
}
