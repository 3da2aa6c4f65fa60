//! Episode samplers: `uniform` (∝ windows per episode) and `aln-reweight`.
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use vadf_api::{rng::Rng, ComponentState, EpisodeSampler, Result, TrainProgress};

use crate::schedule::default_k;
use crate::stats::{RunningStats, PER_TIMESTEP_MIN_COUNT};
use crate::timestep::{check_timesteps, default_reward_momentum, variant_name};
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

/// What the reward of an episode's sample is the batch z-score of.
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
    /// (ℓ − m_k)/(σ_k + 1e-8), m_k and σ_k the running mean and sd of the
    /// losses seen at the sample's timestep k before this batch (momentum
    /// `reward_momentum` per loss; 0 until k has been seen 8 times): "hard
    /// for its k", so an episode's weight measures the episode, not the
    /// timesteps it drew. The batch z-score of it removes the drift of a
    /// falling loss, which m_k lags.
    PerTimestep,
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
    /// The reward: `zscore` of the loss (default), `log_zscore` or `per_timestep`.
    #[serde(default)]
    pub reward: EpisodeReward,
    /// Training timesteps K (`per_timestep` only: one running mean and sd per k).
    #[serde(default = "default_k")]
    pub num_train_timesteps: usize,
    /// Momentum of the per-timestep running mean and variance (`per_timestep` only), per loss seen at k.
    #[serde(default = "default_reward_momentum")]
    pub reward_momentum: f64,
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
            num_train_timesteps: default_k(),
            reward_momentum: default_reward_momentum(),
        }
    }
}

/// ALN's hard-sample re-weighting: one weight w_i per training trajectory.
/// After each batch the reward r = (ℓ − μ)/(σ + 1e-8) is normalised over the
/// batch (of ln(ℓ + 1e-8) with `reward = "log_zscore"`, of the loss
/// standardised at its timestep with `per_timestep`), averaged per episode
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
    /// Running loss statistics per timestep (`per_timestep` only).
    stats: Option<RunningStats>,
}

impl AlnReweight {
    /// A sampler with the given parameters (call `init` before use).
    pub fn new(params: AlnReweightParams) -> Self {
        let stats = (params.reward == EpisodeReward::PerTimestep)
            .then(|| RunningStats::new(params.num_train_timesteps, params.reward_momentum));
        AlnReweight {
            params,
            windows: vec![],
            w: vec![],
            cum: vec![],
            stats,
        }
    }

    /// What the reward z-scores, per sample; `per_timestep` then records the losses.
    fn scores(&mut self, ts: &[i64], losses: &[f32]) -> Result<Vec<f64>, AlnError> {
        let raw = losses.iter().map(|&l| l as f64);
        Ok(match (&mut self.stats, self.params.reward) {
            (Some(stats), _) => {
                check_timesteps(ts, self.params.num_train_timesteps)?;
                let samples: Vec<(usize, f64)> = ts.iter().map(|&t| t as usize).zip(raw).collect();
                stats.standardise_then_observe(&samples, PER_TIMESTEP_MIN_COUNT)
            }
            (None, EpisodeReward::LogZscore) => raw.map(|l| (l + 1e-8).ln()).collect(),
            (None, _) => raw.collect(),
        })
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
        let r = zscore(&self.scores(ts, losses)?);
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
        // f64 tensors, not JSON, so a resumed run gets the exact bits back
        let mut tensors = vec![("weights".into(), tch::Tensor::from_slice(&self.w))];
        if let Some(stats) = &self.stats {
            tensors.extend(stats.state_tensors("stats"));
        }
        Ok(ComponentState {
            json: serde_json::json!({
                "kind": "aln-reweight",
                "n_episodes": self.w.len(),
                "reward": variant_name(&self.params.reward),
            }),
            tensors,
        })
    }

    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_n(&state.json, "aln-reweight", self.w.len())?;
        let want = variant_name(&self.params.reward);
        // (a checkpoint from before `reward` was saved used zscore)
        let found = state
            .json
            .get("reward")
            .and_then(|v| v.as_str())
            .unwrap_or("zscore");
        if found != want {
            return Err(AlnError::State(format!(
                "aln-reweight `reward`: this run has {want}, the checkpoint {found}"
            ))
            .into());
        }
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
        if let Some(stats) = &mut self.stats {
            stats.load("stats", &state.tensors)?;
        }
        self.w = w;
        self.refresh();
        Ok(())
    }
}
