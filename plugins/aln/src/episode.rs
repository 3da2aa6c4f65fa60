//! Episode samplers: `uniform` (∝ windows per episode) and `aln-reweight`.
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use vadf_api::{rng::Rng, ComponentState, EpisodeSampler, Result, TrainProgress};

use crate::{check_losses, cumulative, draw_weighted, zscore, AlnError};

/// Checks `update`'s input: episodes in `0..n`, one timestep and one finite loss each.
fn check_feedback(
    eps: &[usize],
    ts: &[i64],
    losses: &[f32],
    n: usize,
    what: &str,
) -> Result<(), AlnError> {
    if let Some(e) = eps.iter().find(|&&e| e >= n) {
        return Err(AlnError::BadInput(format!(
            "episode {e} is outside 0..{n} (the sampler was initialised with {n} episodes)"
        )));
    }
    if ts.len() != eps.len() {
        return Err(AlnError::BadInput(format!(
            "{what}: {} samples but {} timesteps; pass the timestep of each sample drawn",
            eps.len(),
            ts.len()
        )));
    }
    check_losses(losses, eps.len(), what)
}

fn check_windows(windows: &[usize]) -> Result<(), AlnError> {
    if windows.is_empty() || windows.iter().all(|&w| w == 0) {
        return Err(AlnError::BadInput(
            "episode sampler: no training windows (every episode is empty); \
             check the dataset and the horizon"
                .into(),
        ));
    }
    Ok(())
}

/// Parameters of the `uniform` episode sampler (none).
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct UniformEpisodeParams {}

/// Picks episode i with probability ∝ its number of windows, so that with a
/// uniform window inside the episode every window is equally likely — the
/// same distribution as Diffusion Policy's uniform window sampling.
#[derive(Debug, Clone, Default)]
pub struct UniformEpisodes {
    windows: Vec<usize>,
    cum: Vec<f64>,
}

impl EpisodeSampler for UniformEpisodes {
    fn init(&mut self, windows: &[usize]) -> Result<()> {
        check_windows(windows)?;
        self.windows = windows.to_vec();
        self.cum = cumulative(&windows.iter().map(|&w| w as f64).collect::<Vec<_>>());
        Ok(())
    }
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<usize>> {
        if self.cum.is_empty() {
            return Err(
                AlnError::NotReady("uniform episode sampler: sample before init".into()).into(),
            );
        }
        Ok((0..batch_size)
            .map(|_| draw_weighted(&self.cum, rng.random::<f64>()))
            .collect())
    }
    fn update(
        &mut self,
        eps: &[usize],
        ts: &[i64],
        losses: &[f32],
        _: TrainProgress,
    ) -> Result<()> {
        check_feedback(
            eps,
            ts,
            losses,
            self.windows.len(),
            "uniform episode sampler",
        )?;
        Ok(())
    }
    fn weights(&self) -> Vec<f32> {
        let total: usize = self.windows.iter().sum();
        self.windows
            .iter()
            .map(|&w| w as f32 / total.max(1) as f32)
            .collect()
    }
    fn save_state(&self) -> Result<ComponentState> {
        Ok(ComponentState {
            json: serde_json::json!({ "kind": "uniform", "n_episodes": self.windows.len() }),
            tensors: vec![],
        })
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_n(&state.json, "uniform", self.windows.len())?;
        Ok(())
    }
}

fn check_state_n(json: &serde_json::Value, kind: &str, n: usize) -> Result<(), AlnError> {
    let found_kind = json.get("kind").and_then(|v| v.as_str()).unwrap_or("?");
    if found_kind != kind {
        return Err(AlnError::State(format!(
            "saved by a `{found_kind}` episode sampler, this run uses `{kind}`"
        )));
    }
    let found = json.get("n_episodes").and_then(|v| v.as_u64());
    if found != Some(n as u64) {
        return Err(AlnError::State(format!(
            "n_episodes: this run trains on {n} episodes, the checkpoint on {found:?}; \
             same dataset, val_ratio and seed are needed to resume"
        )));
    }
    Ok(())
}

/// What the reward of an episode's sample is computed from. Neither compares
/// a loss with its timestep's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeReward {
    /// r = (ℓ − μ)/(σ + 1e-8) over the batch (default). The timestep a sample
    /// drew is independent of its episode, so E[r | episode] ranks episodes,
    /// but by their loss at the high-loss timesteps, which dominate σ and
    /// the noise of r.
    #[default]
    Zscore,
    /// The z-score of ln(ℓ + 1e-8): if the loss factors as f(k)·g(episode),
    /// the timestep becomes an additive, episode-independent offset, so every
    /// timestep has the same say in the episode's weight; its variance still
    /// adds noise (only the timesteps themselves could remove it).
    LogZscore,
}

/// Parameters of `aln-reweight`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AlnReweightParams {
    /// α at the start of training (cosine-annealed to `alpha_min`).
    #[serde(default = "default_alpha_max")]
    pub alpha_max: f64,
    /// α at the end of training.
    #[serde(default = "default_alpha_min")]
    pub alpha_min: f64,
    /// Smallest weight (before normalisation); paper: 1e-4.
    #[serde(default = "default_floor")]
    pub floor: f64,
    /// Multiply the sampling probability by the episode's window count, so
    /// that equal weights reproduce the uniform window sampling (default true).
    #[serde(default = "default_true")]
    pub by_windows: bool,
    /// The reward: `zscore` of the loss (default) or `log_zscore`.
    #[serde(default)]
    pub reward: EpisodeReward,
}

fn default_alpha_max() -> f64 {
    0.1
}
fn default_alpha_min() -> f64 {
    0.01
}
fn default_floor() -> f64 {
    1e-4
}
fn default_true() -> bool {
    true
}

impl Default for AlnReweightParams {
    fn default() -> Self {
        AlnReweightParams {
            alpha_max: default_alpha_max(),
            alpha_min: default_alpha_min(),
            floor: default_floor(),
            by_windows: true,
            reward: EpisodeReward::default(),
        }
    }
}

/// ALN's hard-sample re-weighting: one weight w_i per training trajectory.
/// After each batch the reward r = (ℓ − μ)/(σ + 1e-8) is normalised over the
/// batch (of ln(ℓ + 1e-8) with `reward = "log_zscore"`), averaged per episode
/// when an episode occurs several times, and each episode in the batch gets
/// w_i ← (1−α) w_i + α (r_i + 1); then w ← max(w, floor) and w is normalised
/// to mean 1 (so that the target r + 1, whose batch mean is 1, is on the same
/// scale). α follows a cosine from `alpha_max` to `alpha_min` over the
/// planned steps. Batches are drawn with replacement with probability ∝ w_i
/// (× windows_i with `by_windows`).
#[derive(Debug, Clone)]
pub struct AlnReweight {
    params: AlnReweightParams,
    windows: Vec<usize>,
    w: Vec<f64>,
    cum: Vec<f64>,
}

impl AlnReweight {
    /// A sampler with the given parameters (call `init` before use).
    pub fn new(params: AlnReweightParams) -> Self {
        AlnReweight {
            params,
            windows: vec![],
            w: vec![],
            cum: vec![],
        }
    }

    /// α at `progress`: `min + ½(max − min)(1 + cos(π·step/total))`.
    pub fn alpha(&self, progress: TrainProgress) -> f64 {
        let frac = if progress.total_steps == 0 {
            1.0
        } else {
            (progress.step as f64 / progress.total_steps as f64).clamp(0.0, 1.0)
        };
        let (a, b) = (self.params.alpha_min, self.params.alpha_max);
        a + 0.5 * (b - a) * (1.0 + (std::f64::consts::PI * frac).cos())
    }

    fn refresh(&mut self) {
        let p: Vec<f64> = self
            .w
            .iter()
            .zip(&self.windows)
            .map(|(&w, &n)| {
                if self.params.by_windows {
                    w * n as f64
                } else if n == 0 {
                    0.0
                } else {
                    w
                }
            })
            .collect();
        self.cum = cumulative(&p);
    }

    fn normalise(&mut self) {
        let floor = self.params.floor;
        for w in &mut self.w {
            *w = w.max(floor);
        }
        let mean = self.w.iter().sum::<f64>() / self.w.len() as f64;
        for w in &mut self.w {
            *w /= mean;
        }
    }
}

impl EpisodeSampler for AlnReweight {
    fn init(&mut self, windows: &[usize]) -> Result<()> {
        check_windows(windows)?;
        self.windows = windows.to_vec();
        self.w = vec![1.0; windows.len()];
        self.refresh();
        Ok(())
    }

    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<usize>> {
        if self.cum.is_empty() {
            return Err(AlnError::NotReady("aln-reweight: sample before init".into()).into());
        }
        Ok((0..batch_size)
            .map(|_| draw_weighted(&self.cum, rng.random::<f64>()))
            .collect())
    }

    fn update(
        &mut self,
        eps: &[usize],
        ts: &[i64],
        losses: &[f32],
        progress: TrainProgress,
    ) -> Result<()> {
        check_feedback(eps, ts, losses, self.w.len(), "aln-reweight")?;
        let r = zscore(
            &losses
                .iter()
                .map(|&l| match self.params.reward {
                    EpisodeReward::Zscore => l as f64,
                    EpisodeReward::LogZscore => (l as f64 + 1e-8).ln(),
                })
                .collect::<Vec<_>>(),
        );
        let mut sum = std::collections::BTreeMap::<usize, (f64, usize)>::new();
        for (&e, &ri) in eps.iter().zip(&r) {
            let s = sum.entry(e).or_insert((0.0, 0));
            s.0 += ri;
            s.1 += 1;
        }
        let alpha = self.alpha(progress);
        for (e, (s, c)) in sum {
            let ri = s / c as f64;
            self.w[e] = (1.0 - alpha) * self.w[e] + alpha * (ri + 1.0);
        }
        self.normalise();
        self.refresh();
        Ok(())
    }

    fn weights(&self) -> Vec<f32> {
        self.w.iter().map(|&w| w as f32).collect()
    }

    fn save_state(&self) -> Result<ComponentState> {
        Ok(ComponentState {
            json: serde_json::json!({
                "kind": "aln-reweight",
                "n_episodes": self.w.len(),
            }),
            // f64 tensor, not JSON, so a resumed run gets the exact bits back
            tensors: vec![("weights".into(), tch::Tensor::from_slice(&self.w))],
        })
    }

    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_n(&state.json, "aln-reweight", self.w.len())?;
        let t = state
            .tensors
            .iter()
            .find(|(n, _)| n == "weights")
            .map(|(_, t)| t)
            .ok_or_else(|| AlnError::State("aln-reweight: tensor `weights` is missing".into()))?;
        let w: Vec<f64> = Vec::<f64>::try_from(&t.to_kind(tch::Kind::Double).view([-1]))
            .map_err(AlnError::from)?;
        if w.len() != self.w.len() || w.iter().any(|x| !x.is_finite() || *x <= 0.0) {
            return Err(AlnError::State(format!(
                "aln-reweight: expected {} positive finite weights, found {}",
                self.w.len(),
                w.len()
            ))
            .into());
        }
        self.w = w;
        self.refresh();
        Ok(())
    }
}
