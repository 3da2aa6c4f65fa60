//! A sampler drawing k ∝ a running mean of its loss, correct and with one
//! flaw at a time.
use std::sync::atomic::{AtomicU64, Ordering};

use rand::Rng as _;
use vadf_api::rng::Rng;
use vadf_api::testing::conformance::{timestep_sampler::check, ConformanceFailure};
use vadf_api::{ComponentState, Result, TimestepSampler, TrainProgress, VadfError};

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    LoadIgnoresState,
    AcceptsAnyState,
    Unnormalised,
    LongDistribution,
    DrawsK,
    AcceptsNan,
    IgnoresRng,
}

const K: usize = 6;

struct LossMean {
    mean: Vec<f64>,
    flaw: Option<Flaw>,
}

static DRAWS: AtomicU64 = AtomicU64::new(0);

impl LossMean {
    fn has(&self, f: Flaw) -> bool {
        self.flaw == Some(f)
    }
}

impl TimestepSampler for LossMean {
    fn sample(&mut self, batch: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        let total: f64 = self.mean.iter().sum();
        Ok((0..batch)
            .map(|_| {
                if self.has(Flaw::DrawsK) {
                    return K as i64;
                }
                let u = if self.has(Flaw::IgnoresRng) {
                    (DRAWS.fetch_add(1, Ordering::Relaxed) * 37 % 97) as f64 / 97.0
                } else {
                    rng.random::<f64>()
                };
                let mut x = u * total;
                self.mean
                    .iter()
                    .position(|m| {
                        x -= m;
                        x < 0.0
                    })
                    .unwrap_or(K - 1) as i64
            })
            .collect())
    }

    fn update(&mut self, ts: &[i64], losses: &[f32], _: TrainProgress) -> Result<()> {
        if !self.has(Flaw::AcceptsNan) {
            if ts.len() != losses.len() || losses.iter().any(|l| !l.is_finite()) {
                return Err(VadfError::invalid("losses", "one finite loss per timestep"));
            }
        }
        if ts.iter().any(|&t| t < 0 || t as usize >= K) {
            return Err(VadfError::invalid("timesteps", format!("outside 0..{K}")));
        }
        for (&t, &l) in ts.iter().zip(losses) {
            let m = &mut self.mean[t as usize];
            *m = 0.5 * *m + 0.5 * l as f64;
        }
        Ok(())
    }

    fn distribution(&self) -> Vec<f32> {
        let total: f64 = self.mean.iter().sum();
        let mut p: Vec<f32> = self.mean.iter().map(|m| (m / total) as f32).collect();
        if self.has(Flaw::Unnormalised) {
            p[0] += 0.5;
        }
        if self.has(Flaw::LongDistribution) {
            p.push(0.0);
        }
        p
    }

    fn save_state(&self) -> Result<ComponentState> {
        Ok(ComponentState {
            json: serde_json::json!({ "mean": self.mean }),
            tensors: vec![],
        })
    }

    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        let mean: Option<Vec<f64>> = serde_json::from_value(state.json["mean"].clone()).ok();
        match mean {
            _ if self.has(Flaw::LoadIgnoresState) => Ok(()),
            Some(m) if m.len() == K => {
                self.mean = m;
                Ok(())
            }
            _ if self.has(Flaw::AcceptsAnyState) => Ok(()),
            _ => Err(VadfError::invalid(
                "sampler state",
                "not saved by this sampler",
            )),
        }
    }
}

fn run(flaw: Option<Flaw>) -> std::result::Result<(), ConformanceFailure> {
    check(K, || {
        Ok(Box::new(LossMean {
            mean: vec![1.0; K],
            flaw,
        }) as Box<dyn TimestepSampler>)
    })
}

suite_cases! {
    |f| run(f);
    // load state that restores nothing fails
    Flaw::LoadIgnoresState => "load_state does not restore",
    // load state accepting anything fails
    Flaw::AcceptsAnyState => "load_state of an empty state was accepted",
    // a distribution not summing to one fails
    Flaw::Unnormalised => "not 1",
    // a distribution of the wrong length fails
    Flaw::LongDistribution => "one per training timestep",
    // drawing k fails
    Flaw::DrawsK => "outside the training timesteps",
    // accepting nan losses fails
    Flaw::AcceptsNan => "NaN loss was accepted",
    // ignoring the generator fails
    Flaw::IgnoresRng => "from equal generators",
}
