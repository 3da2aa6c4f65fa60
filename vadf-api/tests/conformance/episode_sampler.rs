//! A sampler drawing episodes ∝ windows × a running mean of their loss,
//! correct and with one flaw at a time.
use rand::Rng as _;
use vadf_api::rng::Rng;
use vadf_api::testing::conformance::{episode_sampler::check, ConformanceFailure};
use vadf_api::{ComponentState, EpisodeSampler, Result, TrainProgress, VadfError};

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    DrawsEmptyEpisodes,
    LoadIgnoresState,
    AcceptsForeignState,
    PanicsBeforeInit,
    ShortWeights,
    IgnoresTimesteps,
}

struct Weighted {
    windows: Vec<usize>,
    w: Vec<f64>,
    flaw: Option<Flaw>,
}

impl Weighted {
    fn has(&self, f: Flaw) -> bool {
        self.flaw == Some(f)
    }
}

impl EpisodeSampler for Weighted {
    fn init(&mut self, windows: &[usize]) -> Result<()> {
        if windows.iter().all(|&n| n == 0) {
            return Err(VadfError::invalid(
                "windows",
                "no episode has a training window",
            ));
        }
        self.windows = windows.to_vec();
        self.w = vec![1.0; windows.len()];
        Ok(())
    }

    fn sample(&mut self, batch: usize, rng: &mut Rng) -> Result<Vec<usize>> {
        if self.w.is_empty() && !self.has(Flaw::PanicsBeforeInit) {
            return Err(VadfError::invalid("episode sampler", "sample before init"));
        }
        let p: Vec<f64> = self
            .w
            .iter()
            .zip(&self.windows)
            .map(|(w, &n)| {
                if self.has(Flaw::DrawsEmptyEpisodes) {
                    *w
                } else {
                    w * n as f64
                }
            })
            .collect();
        let total: f64 = p.iter().sum();
        Ok((0..batch)
            .map(|_| {
                let mut x = rng.random::<f64>() * total;
                let i = p.iter().position(|q| {
                    x -= q;
                    x < 0.0
                });
                i.unwrap_or_else(|| {
                    p.iter()
                        .rposition(|&q| q > 0.0)
                        .expect("a drawable episode")
                })
            })
            .collect())
    }

    fn update(
        &mut self,
        eps: &[usize],
        ts: &[i64],
        losses: &[f32],
        _: TrainProgress,
    ) -> Result<()> {
        if eps.len() != losses.len() || losses.iter().any(|l| !l.is_finite()) {
            return Err(VadfError::invalid(
                "losses",
                "one finite loss per episode drawn",
            ));
        }
        if eps.len() != ts.len() && !self.has(Flaw::IgnoresTimesteps) {
            return Err(VadfError::invalid(
                "timesteps",
                "one timestep per episode drawn",
            ));
        }
        if eps.iter().any(|&e| e >= self.w.len()) {
            return Err(VadfError::invalid("episodes", "unknown episode"));
        }
        for (&e, &l) in eps.iter().zip(losses) {
            self.w[e] = 0.5 * self.w[e] + 0.5 * l as f64;
        }
        Ok(())
    }

    fn weights(&self) -> Vec<f32> {
        let n = if self.has(Flaw::ShortWeights) { 1 } else { 0 };
        self.w[n..].iter().map(|&w| w as f32).collect()
    }

    fn save_state(&self) -> Result<ComponentState> {
        Ok(ComponentState {
            json: serde_json::json!({ "w": self.w }),
            tensors: vec![],
        })
    }

    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        let w: Option<Vec<f64>> = serde_json::from_value(state.json["w"].clone()).ok();
        match w {
            _ if self.has(Flaw::LoadIgnoresState) => Ok(()),
            Some(w) if w.len() == self.w.len() || self.has(Flaw::AcceptsForeignState) => {
                self.w = w;
                Ok(())
            }
            _ => Err(VadfError::invalid(
                "sampler state",
                "saved for other episodes",
            )),
        }
    }
}

fn run(flaw: Option<Flaw>) -> std::result::Result<(), ConformanceFailure> {
    check(|| {
        Ok(Box::new(Weighted {
            windows: vec![],
            w: vec![],
            flaw,
        }) as Box<dyn EpisodeSampler>)
    })
}

suite_cases! {
    |f| run(f);
    // drawing an episode without windows fails
    Flaw::DrawsEmptyEpisodes => "only episodes 0, 1 and 3 can be drawn",
    // load state that restores nothing fails
    Flaw::LoadIgnoresState => "load_state does not restore",
    // load state of another episode count fails
    Flaw::AcceptsForeignState => "saved for 4 episodes into 2 was accepted",
    // a panic before init fails
    Flaw::PanicsBeforeInit => "sample before init panicked",
    // weights of the wrong length fail
    Flaw::ShortWeights => "3 entries for 4 episodes",
    // accepting fewer timesteps than episodes fails
    Flaw::IgnoresTimesteps => "2 timesteps for 3 episodes was accepted",
}
