//! Timestep samplers: `uniform`, `importance` (static q*) and `aln` (learned
//! π_φ); `min-snr` and `kim` have modules of their own.
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Tensor};
use vadf_api::{rng::Rng, ComponentState, Result, TimestepSampler, TrainProgress};

use crate::policy::{coefficients, Reduction, SoftmaxPolicy};
use crate::schedule::{default_k, importance_distribution, ScheduleParams};
use crate::stats::{momentum_error, RunningStats, PER_TIMESTEP_MIN_COUNT};
use crate::{check_losses, cumulative, draw_weighted, normalised_reward, AlnError};

pub(crate) fn check_timesteps(ts: &[i64], k: usize) -> Result<(), AlnError> {
    if let Some(t) = ts.iter().find(|&&t| t < 0 || t as usize >= k) {
        return Err(AlnError::BadInput(format!(
            "timestep {t} is outside 0..{k}; the sampler and the noise scheduler disagree on K"
        )));
    }
    Ok(())
}

fn entropy(p: &[f64]) -> f64 {
    -p.iter()
        .filter(|&&x| x > 0.0)
        .map(|&x| x * x.ln())
        .sum::<f64>()
}

/// Entropy (nats) of a distribution given as `f32`, e.g. [`TimestepSampler::distribution`].
pub fn distribution_entropy(p: &[f32]) -> f64 {
    entropy(&p.iter().map(|&x| x as f64).collect::<Vec<_>>())
}

// ---------------------------------------------------------------- uniform

/// Parameters of `uniform`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct UniformParams {
    /// Training timesteps K (the noise scheduler's `num_train_timesteps`).
    #[serde(default = "default_k")]
    pub num_train_timesteps: usize,
}

/// k ~ U{0, …, K−1}: Diffusion Policy's training.
#[derive(Debug, Clone)]
pub struct UniformTimesteps {
    k: usize,
}

impl UniformTimesteps {
    /// A uniform sampler over `k` timesteps.
    pub fn new(k: usize) -> Self {
        UniformTimesteps { k }
    }
}

impl TimestepSampler for UniformTimesteps {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        Ok((0..batch_size)
            .map(|_| rng.random_range(0..self.k) as i64)
            .collect())
    }
    fn update(&mut self, ts: &[i64], losses: &[f32], _: TrainProgress) -> Result<()> {
        check_timesteps(ts, self.k)?;
        check_losses(losses, ts.len(), "uniform timestep sampler")?;
        Ok(())
    }
    fn distribution(&self) -> Vec<f32> {
        vec![1.0 / self.k as f32; self.k]
    }
    fn save_state(&self) -> Result<ComponentState> {
        Ok(ComponentState {
            json: serde_json::json!({ "kind": "uniform", "num_train_timesteps": self.k }),
            tensors: vec![],
        })
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_k(&state.json, "uniform", self.k)?;
        Ok(())
    }
}

pub(crate) fn check_state_k(
    json: &serde_json::Value,
    kind: &str,
    k: usize,
) -> Result<(), AlnError> {
    let found_kind = json.get("kind").and_then(|v| v.as_str()).unwrap_or("?");
    if found_kind != kind {
        return Err(AlnError::State(format!(
            "saved by a `{found_kind}` timestep sampler, this run uses `{kind}`"
        )));
    }
    let found_k = json.get("num_train_timesteps").and_then(|v| v.as_u64());
    if found_k != Some(k as u64) {
        return Err(AlnError::State(format!(
            "num_train_timesteps: expected {k}, found {found_k:?}"
        )));
    }
    Ok(())
}

// ---------------------------------------------------------------- importance

/// Parameters of `importance`: the noise schedule (top-level keys) and `debias`.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ImportanceParams {
    /// The noise scheduler's β schedule.
    #[serde(flatten)]
    pub schedule: ScheduleParams,
    /// Weight each sample's loss by 1/(K·q(k)) so the expected loss is the uniform one.
    #[serde(default)]
    pub debias: bool,
}

/// k ~ q*(k) ∝ β_k² / (2 α_k (1 − ᾱ_k)), fixed for the whole run.
#[derive(Debug, Clone)]
pub struct ImportanceSampler {
    q: Vec<f64>,
    cum: Vec<f64>,
    debias: bool,
}

impl ImportanceSampler {
    /// From the β of each training timestep (e.g. `NoiseScheduler::betas`).
    pub fn from_betas(betas: &[f64], debias: bool) -> Result<Self> {
        if betas.is_empty() || betas.iter().any(|&b| !(b > 0.0 && b < 1.0)) {
            return Err(AlnError::BadInput(
                "importance sampler: betas must be non-empty and each in (0, 1)".into(),
            )
            .into());
        }
        let q = importance_distribution(betas);
        if q.iter().any(|x| !x.is_finite()) {
            return Err(AlnError::BadInput(
                "importance sampler: q*(k) is not finite for these betas".into(),
            )
            .into());
        }
        Ok(ImportanceSampler {
            cum: cumulative(&q),
            q,
            debias,
        })
    }
}

impl ImportanceSampler {
    /// From a noise scheduler's β, so the two cannot disagree.
    pub fn from_scheduler(noise: &dyn vadf_api::NoiseScheduler, debias: bool) -> Result<Self> {
        Self::from_betas(noise.betas(), debias)
    }
}

impl TimestepSampler for ImportanceSampler {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        Ok((0..batch_size)
            .map(|_| draw_weighted(&self.cum, rng.random::<f64>()) as i64)
            .collect())
    }
    fn loss_weights(&self, ts: &[i64]) -> Vec<f32> {
        let k = self.q.len() as f64;
        ts.iter()
            .map(|&t| {
                if self.debias {
                    (1.0 / (k * self.q[t as usize])) as f32
                } else {
                    1.0
                }
            })
            .collect()
    }
    fn update(&mut self, ts: &[i64], losses: &[f32], _: TrainProgress) -> Result<()> {
        check_timesteps(ts, self.q.len())?;
        check_losses(losses, ts.len(), "importance timestep sampler")?;
        Ok(())
    }
    fn distribution(&self) -> Vec<f32> {
        self.q.iter().map(|&x| x as f32).collect()
    }
    fn save_state(&self) -> Result<ComponentState> {
        Ok(ComponentState {
            json: serde_json::json!({ "kind": "importance", "num_train_timesteps": self.q.len() }),
            tensors: vec![],
        })
    }
    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_k(&state.json, "importance", self.q.len())?;
        Ok(())
    }
}

// ---------------------------------------------------------------- aln

/// Which timesteps the REINFORCE reward favours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RewardSign {
    /// s = +1: mass moves to high-reward (high-loss) timesteps (the paper's prose; default).
    #[default]
    HighLoss,
    /// s = −1: mass moves to low-loss timesteps (the paper's algorithm box).
    LowLoss,
}

/// What the reward of a sample compares its loss with. Either way the
/// objective's fixed point is π ∝ exp(r̄(k)/λ) (λ/B with `reduction = "sum"`),
/// r̄(k) the expected reward at k.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TimestepReward {
    /// r = s·(ℓ − μ)/(σ + 1e-8) over the batch (default): r̄(k) is how much
    /// k's loss exceeds the other timesteps', so π tilts toward the high-loss
    /// timesteps (s = +1).
    #[default]
    Zscore,
    /// r = s·(ℓ − m_k)/(σ_k + 1e-8), m_k and σ_k the running mean and sd of
    /// the losses seen at k before this batch (momentum `reward_momentum` per
    /// loss; r = 0 until k has been seen 8 times): "hard for that k". While
    /// k's loss is stationary r̄(k) ≈ 0, so the fixed point is uniform; π
    /// tilts only toward timesteps whose loss rises above its running mean
    /// (s = +1) or falls below it (s = −1).
    PerTimestep,
}

/// Parameters of `aln`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AlnParams {
    /// Training timesteps K.
    #[serde(default = "default_k")]
    pub num_train_timesteps: usize,
    /// Size of the sinusoidal embedding of k.
    #[serde(default = "default_embed")]
    pub embed_dim: usize,
    /// Hidden width of the 3-layer MLP (paper: 256).
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Entropy bonus λ (paper: 10); the fixed point is π ∝ exp(r̄(k)/λ).
    #[serde(default = "default_lambda")]
    pub entropy_coef: f64,
    /// Batch reduction of the REINFORCE term: `mean` (default, the paper) or `sum` (λ acts as λ/B).
    #[serde(default)]
    pub reduction: Reduction,
    /// The reward: `zscore` over the batch (default) or `per_timestep`.
    #[serde(default)]
    pub reward: TimestepReward,
    /// Momentum of the per-timestep running mean and variance (`per_timestep`), per loss seen at k.
    #[serde(default = "default_reward_momentum")]
    pub reward_momentum: f64,
    /// Uniform warm-up W in optimiser steps (paper: 500).
    #[serde(default = "default_warmup")]
    pub warmup_steps: usize,
    /// `high-loss` (default) or `low-loss`.
    #[serde(default)]
    pub reward_sign: RewardSign,
    /// Weight each sample's diffusion loss by 1/(K·π(k)).
    #[serde(default)]
    pub debias: bool,
    /// Learning rate of the sampler's own Adam.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Whether π_φ also learns during the warm-up (from the uniform samples).
    #[serde(default = "default_true")]
    pub learn_during_warmup: bool,
    /// Seed of the MLP's initial weights; defaults to the run seed.
    #[serde(default)]
    pub seed: Option<u64>,
}

fn default_embed() -> usize {
    128
}
fn default_hidden() -> usize {
    256
}
fn default_lambda() -> f64 {
    10.0
}
pub(crate) fn default_reward_momentum() -> f64 {
    0.99
}
fn default_warmup() -> usize {
    500
}
fn default_lr() -> f64 {
    1e-3
}
fn default_true() -> bool {
    true
}

impl Default for AlnParams {
    fn default() -> Self {
        AlnParams {
            num_train_timesteps: default_k(),
            embed_dim: default_embed(),
            hidden: default_hidden(),
            entropy_coef: default_lambda(),
            reduction: Reduction::default(),
            reward: TimestepReward::default(),
            reward_momentum: default_reward_momentum(),
            warmup_steps: default_warmup(),
            reward_sign: RewardSign::default(),
            debias: false,
            lr: default_lr(),
            learn_during_warmup: true,
            seed: None,
        }
    }
}

/// Diffusion Policy's sinusoidal embedding of integer timesteps `0..k`:
/// frequencies `exp(−i·ln(10⁴)/(half−1))`, output `[sin, cos]`; `[k, dim]`.
pub fn sinusoidal_embedding(k: usize, dim: usize) -> Tensor {
    let half = dim / 2;
    let denom = (half.max(2) - 1) as f64;
    let mut v = Vec::with_capacity(k * dim);
    for t in 0..k {
        let mut row = vec![0f32; dim];
        for i in 0..half {
            let f = (-(i as f64) * (10000f64).ln() / denom).exp();
            row[i] = (t as f64 * f).sin() as f32;
            row[half + i] = (t as f64 * f).cos() as f32;
        }
        v.extend(row);
    }
    Tensor::from_slice(&v).view([k as i64, dim as i64])
}

/// The learned sampler π_φ(k): sinusoidal embedding of k → Linear → SiLU →
/// Linear → SiLU → Linear(·, 1), one logit per k, softmax over K; trained by
/// REINFORCE with loss `mean_b(−r_b·log π(k_b)) − λ·H(π)` (`Σ_b` with
/// `reduction = "sum"`). Lives on the CPU in its own VarStore with its own
/// Adam; the backbone is never touched.
pub struct AlnSampler {
    params: AlnParams,
    policy: SoftmaxPolicy<nn::Sequential>,
    /// Per-timestep loss statistics, for `reward = "per_timestep"` only.
    stats: Option<RunningStats>,
    /// Updates received (≈ optimiser steps of the backbone).
    step: usize,
    /// Whether the last `sample` call drew from π (false in warm-up).
    last_from_pi: bool,
}

impl std::fmt::Debug for AlnSampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AlnSampler")
            .field("params", &self.params)
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

impl AlnSampler {
    /// Builds the sampler; `seed` initialises the MLP (torch's Linear init,
    /// U(±1/√fan_in), drawn from a ChaCha8 stream, not torch's global RNG).
    pub fn new(params: AlnParams, seed: u64) -> Result<Self> {
        if params.num_train_timesteps < 2 || params.embed_dim < 4 || params.hidden == 0 {
            return Err(AlnError::BadInput(format!(
                "aln: need num_train_timesteps >= 2, embed_dim >= 4, hidden >= 1; got {}, {}, {}",
                params.num_train_timesteps, params.embed_dim, params.hidden
            ))
            .into());
        }
        if let Some(e) = momentum_error(params.reward_momentum) {
            return Err(AlnError::BadInput(format!("aln: reward_momentum {e}")).into());
        }
        let vs = nn::VarStore::new(Device::Cpu);
        let root = vs.root();
        let (e, h) = (params.embed_dim as i64, params.hidden as i64);
        let net = nn::seq()
            .add(nn::linear(&root / "l0", e, h, Default::default()))
            .add_fn(|x| x.silu())
            .add(nn::linear(&root / "l1", h, h, Default::default()))
            .add_fn(|x| x.silu())
            .add(nn::linear(&root / "l2", h, 1, Default::default()));
        let mut rng = vadf_api::rng::seeded(params.seed.unwrap_or(seed) ^ 0xA1A1_5A3D);
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        tch::no_grad(|| {
            for (name, mut t) in vars {
                let layer = name.split('.').next().unwrap_or("");
                let fan_in = match layer {
                    "l0" => e,
                    _ => h,
                };
                let bound = 1.0 / (fan_in as f64).sqrt();
                let n = t.numel();
                let vals: Vec<f32> = (0..n)
                    .map(|_| rng.random_range(-bound..bound) as f32)
                    .collect();
                t.copy_(&Tensor::from_slice(&vals).view(t.size().as_slice()));
            }
        });
        let emb = sinusoidal_embedding(params.num_train_timesteps, params.embed_dim);
        let policy = SoftmaxPolicy::new(vs, net, emb, params.lr);
        let stats = (params.reward == TimestepReward::PerTimestep)
            .then(|| RunningStats::new(params.num_train_timesteps, params.reward_momentum));
        Ok(AlnSampler {
            params,
            policy,
            stats,
            step: 0,
            last_from_pi: false,
        })
    }

    /// The parameters in use.
    pub fn params(&self) -> &AlnParams {
        &self.params
    }

    /// The current π as `f64`.
    pub fn probs(&self) -> &[f64] {
        self.policy.probs()
    }

    fn in_warmup(&self) -> bool {
        self.step < self.params.warmup_steps
    }

    /// The unsigned reward of each sample; `per_timestep` then records the losses.
    fn rewards(&mut self, ts: &[i64], losses: &[f32]) -> Vec<f64> {
        match &mut self.stats {
            None => normalised_reward(losses),
            Some(stats) => {
                let samples: Vec<(usize, f64)> = ts
                    .iter()
                    .zip(losses)
                    .map(|(&t, &l)| (t as usize, l as f64))
                    .collect();
                stats.standardise_then_observe(&samples, PER_TIMESTEP_MIN_COUNT)
            }
        }
    }
}

/// The serde name of a unit enum variant (`"per_timestep"`), for states and messages.
pub(crate) fn variant_name<T: Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|j| j.as_str().map(str::to_owned))
        .unwrap_or_default()
}

impl TimestepSampler for AlnSampler {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        let k = self.params.num_train_timesteps;
        self.last_from_pi = !self.in_warmup();
        Ok((0..batch_size)
            .map(|_| {
                if self.last_from_pi {
                    self.policy.draw(rng.random::<f64>())
                } else {
                    rng.random_range(0..k) as i64
                }
            })
            .collect())
    }

    fn loss_weights(&self, ts: &[i64]) -> Vec<f32> {
        let k = self.params.num_train_timesteps as f64;
        ts.iter()
            .map(|&t| {
                if self.params.debias && self.last_from_pi {
                    (1.0 / (k * self.probs()[t as usize].max(1e-12))) as f32
                } else {
                    1.0
                }
            })
            .collect()
    }

    fn update(&mut self, ts: &[i64], losses: &[f32], progress: TrainProgress) -> Result<()> {
        check_timesteps(ts, self.params.num_train_timesteps)?;
        check_losses(losses, ts.len(), "aln timestep sampler")?;
        let learn = !self.in_warmup() || self.params.learn_during_warmup;
        self.step = progress.step + 1;
        // (per_timestep's statistics also learn while π does not)
        let rewards = self.rewards(ts, losses);
        if !learn || ts.is_empty() {
            return Ok(());
        }
        let sign = match self.params.reward_sign {
            RewardSign::HighLoss => 1.0,
            RewardSign::LowLoss => -1.0,
        };
        let signed: Vec<f64> = rewards.iter().map(|r| sign * r).collect();
        let c = coefficients(
            ts,
            &signed,
            self.params.num_train_timesteps,
            self.params.reduction,
        );
        self.policy.step(&c, self.params.entropy_coef)?;
        Ok(())
    }

    fn distribution(&self) -> Vec<f32> {
        self.probs().iter().map(|&x| x as f32).collect()
    }

    fn save_state(&self) -> Result<ComponentState> {
        let json = serde_json::json!({
            "kind": "aln",
            "num_train_timesteps": self.params.num_train_timesteps,
            "embed_dim": self.params.embed_dim,
            "hidden": self.params.hidden,
            "reward": variant_name(&self.params.reward),
            "step": self.step,
            "last_from_pi": self.last_from_pi,
        });
        let stats = self
            .stats
            .as_ref()
            .map(|s| s.state_tensors("stats"))
            .unwrap_or_default();
        Ok(self.policy.save(json, stats))
    }

    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_k(&state.json, "aln", self.params.num_train_timesteps)?;
        let reward = variant_name(&self.params.reward);
        for (key, want) in [
            ("embed_dim", self.params.embed_dim.to_string()),
            ("hidden", self.params.hidden.to_string()),
            ("reward", reward),
        ] {
            // (a checkpoint from before `reward` existed used zscore)
            let found = match state.json.get(key) {
                Some(serde_json::Value::String(s)) => s.clone(),
                Some(v) => v.to_string(),
                None if key == "reward" => "zscore".into(),
                None => "nothing".into(),
            };
            if found != want {
                return Err(AlnError::State(format!(
                    "aln `{key}`: this run has {want}, the checkpoint {found}"
                ))
                .into());
            }
        }
        if let Some(stats) = &mut self.stats {
            stats.load("stats", &state.tensors)?;
        }
        self.policy.load(state)?;
        self.step = state
            .json
            .get("step")
            .and_then(|v| v.as_u64())
            .ok_or_else(|| AlnError::State("`step` is missing".into()))?
            as usize;
        self.last_from_pi = state
            .json
            .get("last_from_pi")
            .and_then(|v| v.as_bool())
            .unwrap_or(false);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reusing the refresh forward's graph gives exactly the updates of a
    /// fresh forward in every step.
    #[test]
    fn cached_forward_updates_exactly_like_a_fresh_one() {
        tch::set_num_threads(1);
        let p = AlnParams {
            num_train_timesteps: 12,
            embed_dim: 8,
            hidden: 16,
            warmup_steps: 2,
            entropy_coef: 0.5,
            ..Default::default()
        };
        let mut a = AlnSampler::new(p.clone(), 3).unwrap();
        let mut b = AlnSampler::new(p, 3).unwrap();
        let (mut ra, mut rb) = (vadf_api::rng::seeded(1), vadf_api::rng::seeded(1));
        for step in 0..8 {
            let pr = TrainProgress {
                step,
                total_steps: 8,
            };
            let ta = a.sample(16, &mut ra).unwrap();
            let tb = b.sample(16, &mut rb).unwrap();
            assert_eq!(ta, tb);
            let losses: Vec<f32> = ta.iter().map(|&t| (t as f32 - 4.0).abs()).collect();
            assert!(a.policy.lp_graph.is_some());
            b.policy.lp_graph = None; // forces the second forward the sampler used to run
            a.update(&ta, &losses, pr).unwrap();
            b.update(&tb, &losses, pr).unwrap();
            assert_eq!(a.probs(), b.probs(), "step {step}");
        }
        assert!(a.probs().iter().any(|&x| (x - 1.0 / 12.0).abs() > 1e-4));
    }
}
