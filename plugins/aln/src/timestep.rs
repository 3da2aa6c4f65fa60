//! Timestep samplers: `uniform`, `importance` (static q*) and `aln` (learned π_φ).
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Device, Kind, Tensor};
use vadf_api::{rng::Rng, ComponentState, Result, TimestepSampler, TrainProgress};
use vadf_nn::optim::{Adam, AdamConfig};

use crate::schedule::{betas, importance_distribution, BetaSchedule};
use crate::{check_losses, cumulative, draw_weighted, normalised_reward, AlnError};

fn check_timesteps(ts: &[i64], k: usize) -> Result<(), AlnError> {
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

fn default_k() -> usize {
    100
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

fn check_state_k(json: &serde_json::Value, kind: &str, k: usize) -> Result<(), AlnError> {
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

/// Parameters of `importance`. The β schedule must be the noise scheduler's:
/// give the same `num_train_timesteps`, `beta_schedule`, `beta_start`,
/// `beta_end` (defaults are Diffusion Policy's), or explicit `betas`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ImportanceParams {
    /// Training timesteps K.
    #[serde(default = "default_k")]
    pub num_train_timesteps: usize,
    /// β schedule: `linear`, `scaled_linear` or `squaredcos_cap_v2` (default).
    #[serde(default)]
    pub beta_schedule: BetaSchedule,
    /// First β of linear schedules.
    #[serde(default = "default_beta_start")]
    pub beta_start: f64,
    /// Last β of linear schedules.
    #[serde(default = "default_beta_end")]
    pub beta_end: f64,
    /// Explicit β per timestep; overrides the schedule keys (length must be K).
    #[serde(default)]
    pub betas: Option<Vec<f64>>,
    /// Weight each sample's loss by 1/(K·q(k)) so the expected loss is the uniform one.
    #[serde(default)]
    pub debias: bool,
}

fn default_beta_start() -> f64 {
    1e-4
}
fn default_beta_end() -> f64 {
    0.02
}

impl ImportanceParams {
    /// The β sequence these parameters describe.
    pub fn resolve_betas(&self) -> Vec<f64> {
        self.betas.clone().unwrap_or_else(|| {
            betas(
                self.beta_schedule,
                self.num_train_timesteps,
                self.beta_start,
                self.beta_end,
            )
        })
    }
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
    /// r = +(ℓ − μ)/σ: mass moves to high-loss timesteps (the paper's prose; default).
    #[default]
    HighLoss,
    /// r = −(ℓ − μ)/σ: mass moves to low-loss timesteps (the paper's algorithm box).
    LowLoss,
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
    /// Entropy bonus λ (paper: 10).
    #[serde(default = "default_lambda")]
    pub entropy_coef: f64,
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
/// REINFORCE with loss `mean_b(−r_b·log π(k_b)) − λ·H(π)`. Lives on the CPU in
/// its own VarStore with its own Adam; the backbone is never touched.
pub struct AlnSampler {
    params: AlnParams,
    vs: nn::VarStore,
    net: nn::Sequential,
    emb: Tensor,
    opt: Adam,
    probs: Vec<f64>,
    cum: Vec<f64>,
    /// log π with its autograd graph, from the forward that computed `probs`
    /// (the current weights): the next update back-propagates through it
    /// instead of running the same forward again.
    lp_graph: Option<Tensor>,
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
        let opt = Adam::new(
            &vs,
            AdamConfig {
                lr: params.lr,
                ..Default::default()
            },
        );
        let emb = sinusoidal_embedding(params.num_train_timesteps, params.embed_dim);
        let mut s = AlnSampler {
            params,
            vs,
            net,
            emb,
            opt,
            probs: vec![],
            cum: vec![],
            lp_graph: None,
            step: 0,
            last_from_pi: false,
        };
        s.refresh();
        Ok(s)
    }

    /// The parameters in use.
    pub fn params(&self) -> &AlnParams {
        &self.params
    }

    /// The current π as `f64`.
    pub fn probs(&self) -> &[f64] {
        &self.probs
    }

    fn log_probs(&self) -> Tensor {
        self.net
            .forward(&self.emb)
            .view([-1])
            .log_softmax(0, Kind::Float)
    }

    /// Recomputes π from the current weights; the forward keeps its graph
    /// for the next [`TimestepSampler::update`], so a training step costs one
    /// forward, one backward and one Adam step of π_φ (not two forwards).
    fn refresh(&mut self) {
        let lp = self.log_probs();
        let p = tch::no_grad(|| lp.detach().exp().to_kind(Kind::Double));
        let p: Vec<f64> = Vec::<f64>::try_from(&p).unwrap_or_default();
        self.cum = cumulative(&p);
        self.probs = p;
        self.lp_graph = Some(lp);
    }

    fn in_warmup(&self) -> bool {
        self.step < self.params.warmup_steps
    }
}

impl TimestepSampler for AlnSampler {
    fn sample(&mut self, batch_size: usize, rng: &mut Rng) -> Result<Vec<i64>> {
        let k = self.params.num_train_timesteps;
        self.last_from_pi = !self.in_warmup();
        Ok((0..batch_size)
            .map(|_| {
                if self.last_from_pi {
                    draw_weighted(&self.cum, rng.random::<f64>()) as i64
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
                    (1.0 / (k * self.probs[t as usize].max(1e-12))) as f32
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
        if !learn || ts.is_empty() {
            return Ok(());
        }
        let sign = match self.params.reward_sign {
            RewardSign::HighLoss => 1.0,
            RewardSign::LowLoss => -1.0,
        };
        // mean_b(−r_b log π(k_b)) = −Σ_k c_k log π(k), c_k = Σ_{b: k_b = k} r_b / B:
        // (a dense dot product; the same value as gathering log π at the drawn k)
        let b = ts.len() as f64;
        let mut c = vec![0f32; self.params.num_train_timesteps];
        for (&t, r) in ts.iter().zip(normalised_reward(losses)) {
            c[t as usize] += (sign * r / b) as f32;
        }
        let c = Tensor::from_slice(&c);
        self.opt.zero_grad();
        // the graph of the forward that gave the π these timesteps were drawn
        // from (the weights have not changed since)
        let lp = match self.lp_graph.take() {
            // (a refresh under a caller's no_grad has no graph to reuse)
            Some(lp) if lp.requires_grad() => lp,
            _ => self.log_probs(),
        };
        let h = -(lp.exp() * &lp).sum(Kind::Float);
        let loss = -(c * &lp).sum(Kind::Float) - h * self.params.entropy_coef;
        loss.f_backward().map_err(AlnError::from)?;
        self.opt.step();
        self.refresh();
        Ok(())
    }

    fn distribution(&self) -> Vec<f32> {
        self.probs.iter().map(|&x| x as f32).collect()
    }

    fn save_state(&self) -> Result<ComponentState> {
        let mut tensors: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(n, t)| (format!("net.{n}"), t.detach().copy()))
            .collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        tensors.extend(
            self.opt
                .state_tensors("adam.")
                .into_iter()
                .map(|(n, t)| (n, t.copy())),
        );
        Ok(ComponentState {
            json: serde_json::json!({
                "kind": "aln",
                "num_train_timesteps": self.params.num_train_timesteps,
                "embed_dim": self.params.embed_dim,
                "hidden": self.params.hidden,
                "step": self.step,
                "adam_step": self.opt.step_count(),
                "last_from_pi": self.last_from_pi,
            }),
            tensors,
        })
    }

    fn load_state(&mut self, state: &ComponentState) -> Result<()> {
        check_state_k(&state.json, "aln", self.params.num_train_timesteps)?;
        for key in ["embed_dim", "hidden"] {
            let want = if key == "hidden" {
                self.params.hidden
            } else {
                self.params.embed_dim
            };
            let found = state.json.get(key).and_then(|v| v.as_u64());
            if found != Some(want as u64) {
                return Err(AlnError::State(format!(
                    "aln `{key}`: this run has {want}, the checkpoint {found:?}"
                ))
                .into());
            }
        }
        vadf_nn::load_strict(
            &self.vs,
            &vadf_nn::strip_prefix(&state.tensors, "net"),
            |_| false,
        )
        .map_err(|e| AlnError::from(e.map_names(|n| format!("net.{n}"))))?;
        let adam_step = state
            .json
            .get("adam_step")
            .and_then(|v| v.as_u64())
            .ok_or_else(|| AlnError::State("`adam_step` is missing".into()))?;
        self.opt
            .load_state(adam_step, &state.tensors, "adam.")
            .map_err(AlnError::from)?;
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
        self.refresh();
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
            assert!(a.lp_graph.is_some());
            b.lp_graph = None; // forces the second forward the sampler used to run
            a.update(&ta, &losses, pr).unwrap();
            b.update(&tb, &losses, pr).unwrap();
            assert_eq!(a.probs(), b.probs(), "step {step}");
        }
        assert!(a.probs().iter().any(|&x| (x - 1.0 / 12.0).abs() > 1e-4));
    }
}
