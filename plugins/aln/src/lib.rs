//! # vadf-aln
//!
//! ALN (Adaptive Loss Navigation), the training-time half of VADF:
//!
//! - [`TimestepSampler`](vadf_api::TimestepSampler) plugins `uniform`,
//!   `importance` (the static q*(k) ∝ β_k² / (2 α_k (1 − ᾱ_k))), `aln`
//!   (a learned π_φ(k): sinusoidal embedding → 3-layer MLP → softmax over K,
//!   trained by REINFORCE on the batch-normalised per-sample loss) and the
//!   literature baselines `min-snr` (uniform k, Min-SNR-γ loss weights) and
//!   `kim` (π over bands of k rewarded by the rate of loss decrease).
//! - [`EpisodeSampler`](vadf_api::EpisodeSampler) plugins `uniform` (∝ windows per
//!   episode, Diffusion Policy's uniform window sampling) and `aln-reweight`
//!   (one weight per trajectory, EMA update with cosine-annealed α; its
//!   `per_timestep` reward compares each loss with its timestep's).
//!
//! None of them touches the backbone: they only see timesteps, episode
//! indices and per-sample losses, so they work with any `Denoiser`,
//! dynamically loaded ones included.
#![warn(missing_docs)]

pub mod episode;
pub mod kim;
pub mod min_snr;
mod policy;
pub mod schedule;
mod stats;
pub mod timestep;

pub use episode::{
    AlnReweight, AlnReweightParams, EpisodeReward, UniformEpisodeParams, UniformEpisodes,
};
pub use kim::{KimParams, KimSampler};
pub use min_snr::{MinSnrParams, MinSnrSampler};
pub use policy::Reduction;
pub use timestep::{
    AlnParams, AlnSampler, ImportanceParams, ImportanceSampler, RewardSign, TimestepReward,
    UniformParams, UniformTimesteps,
};

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum AlnError {
    /// A sampler was used before it was set up (e.g. `sample` before `init`).
    #[error("{0}")]
    NotReady(String),
    /// Input from the trainer is inconsistent (lengths, ranges, NaN).
    #[error("{0}")]
    BadInput(String),
    /// A saved state does not fit this sampler.
    #[error("sampler state: {0}")]
    State(String),
    /// Saved network weights or optimiser moments do not fit.
    #[error("sampler state: {0}")]
    Tensors(#[from] vadf_nn::NnError),
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

impl From<AlnError> for vadf_api::VadfError {
    fn from(e: AlnError) -> Self {
        vadf_api::VadfError::plugin("vadf-aln", e)
    }
}

/// Batch-normalised reward `(ℓ − μ)/(σ + 1e-8)`, σ the unbiased standard
/// deviation (torch's `std()` default); a batch of one gets reward 0.
pub fn normalised_reward(losses: &[f32]) -> Vec<f64> {
    zscore(&losses.iter().map(|&l| l as f64).collect::<Vec<_>>())
}

/// `(x − μ)/(σ + 1e-8)` over `xs`, σ unbiased; fewer than two values give 0.
pub(crate) fn zscore(xs: &[f64]) -> Vec<f64> {
    let n = xs.len();
    if n < 2 {
        return vec![0.0; n];
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    let var = xs.iter().map(|&x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let sd = var.sqrt();
    xs.iter().map(|&x| (x - mean) / (sd + 1e-8)).collect()
}

pub(crate) fn check_losses(losses: &[f32], n: usize, what: &str) -> Result<(), AlnError> {
    if losses.len() != n {
        return Err(AlnError::BadInput(format!(
            "{what}: {n} samples but {} losses; pass one loss per sample drawn",
            losses.len()
        )));
    }
    if let Some((i, l)) = losses.iter().enumerate().find(|(_, l)| !l.is_finite()) {
        return Err(AlnError::BadInput(format!(
            "{what}: loss of sample {i} is {l}; the diffusion loss diverged"
        )));
    }
    Ok(())
}

/// Draws an index from unnormalised non-negative weights with one uniform draw.
pub(crate) fn draw_weighted(cum: &[f64], u: f64) -> usize {
    let total = *cum.last().expect("non-empty");
    let x = u * total;
    cum.partition_point(|&c| c <= x).min(cum.len() - 1)
}

pub(crate) fn cumulative(w: &[f64]) -> Vec<f64> {
    let mut acc = 0.0;
    w.iter()
        .map(|x| {
            acc += x;
            acc
        })
        .collect()
}

mod register {
    use vadf_api::{
        BuildContext, Constructor, EpisodeSampler, PluginEntry, Result, TimestepSampler,
    };

    use crate::episode::UniformEpisodeParams;
    use crate::schedule::ScheduleParams;
    use crate::*;

    fn check_k(ctx: &BuildContext, k: usize) -> Result<()> {
        ctx.check_range("num_train_timesteps", k, 1, 1_000_000)
    }

    fn validate_uniform(ctx: &BuildContext, t: &toml::Table) -> Result<()> {
        let p: UniformParams = ctx.parse(t)?;
        check_k(ctx, p.num_train_timesteps)
    }
    fn build_uniform(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn TimestepSampler>> {
        let p: UniformParams = ctx.parse(t)?;
        check_k(ctx, p.num_train_timesteps)?;
        Ok(Box::new(UniformTimesteps::new(p.num_train_timesteps)))
    }

    /// Checks a noise schedule description (`importance`, `min-snr`).
    fn check_schedule(ctx: &BuildContext, p: &ScheduleParams) -> Result<()> {
        check_k(ctx, p.num_train_timesteps)?;
        if let Some(b) = &p.betas {
            if b.len() != p.num_train_timesteps {
                return Err(ctx.config_error(
                    "betas",
                    format!(
                        "{} values but num_train_timesteps = {}; give one β per timestep",
                        b.len(),
                        p.num_train_timesteps
                    ),
                ));
            }
            if b.iter().any(|&x| !(x > 0.0 && x < 1.0)) {
                return Err(ctx.config_error("betas", "every β must lie in (0, 1)"));
            }
        } else {
            ctx.check_range("beta_start", p.beta_start, 1e-12, 0.999)?;
            ctx.check_range("beta_end", p.beta_end, 1e-12, 0.999)?;
        }
        Ok(())
    }

    fn importance_params(ctx: &BuildContext, t: &toml::Table) -> Result<ImportanceParams> {
        let p: ImportanceParams = ctx.parse(t)?;
        check_schedule(ctx, &p.schedule)?;
        Ok(p)
    }
    fn validate_importance(ctx: &BuildContext, t: &toml::Table) -> Result<()> {
        importance_params(ctx, t).map(|_| ())
    }
    fn build_importance(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn TimestepSampler>> {
        let p = importance_params(ctx, t)?;
        Ok(Box::new(ImportanceSampler::from_betas(
            &p.schedule.resolve_betas(),
            p.debias,
        )?))
    }

    fn min_snr_params(ctx: &BuildContext, t: &toml::Table) -> Result<MinSnrParams> {
        let p: MinSnrParams = ctx.parse(t)?;
        check_schedule(ctx, &p.schedule)?;
        ctx.check_range("gamma", p.gamma, 1e-6, 1e6)?;
        Ok(p)
    }
    fn validate_min_snr(ctx: &BuildContext, t: &toml::Table) -> Result<()> {
        min_snr_params(ctx, t).map(|_| ())
    }
    fn build_min_snr(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn TimestepSampler>> {
        Ok(Box::new(MinSnrSampler::from_params(&min_snr_params(
            ctx, t,
        )?)?))
    }

    fn check_lr(ctx: &BuildContext, lr: f64) -> Result<()> {
        if !(lr > 0.0 && lr <= 1.0) {
            return Err(ctx.config_error("lr", format!("{lr} is out of range; valid: (0, 1]")));
        }
        Ok(())
    }
    fn check_momentum(ctx: &BuildContext, key: &str, m: f64) -> Result<()> {
        match crate::stats::momentum_error(m) {
            Some(e) => Err(ctx.config_error(key, e)),
            None => Ok(()),
        }
    }

    fn aln_params(ctx: &BuildContext, t: &toml::Table) -> Result<AlnParams> {
        let p: AlnParams = ctx.parse(t)?;
        ctx.check_range("num_train_timesteps", p.num_train_timesteps, 2, 1_000_000)?;
        ctx.check_range("embed_dim", p.embed_dim, 4, 4096)?;
        ctx.check_range("hidden", p.hidden, 1, 65536)?;
        ctx.check_range("entropy_coef", p.entropy_coef, 0.0, 1e6)?;
        check_momentum(ctx, "reward_momentum", p.reward_momentum)?;
        check_lr(ctx, p.lr)?;
        Ok(p)
    }
    fn validate_aln(ctx: &BuildContext, t: &toml::Table) -> Result<()> {
        aln_params(ctx, t).map(|_| ())
    }
    fn build_aln(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn TimestepSampler>> {
        let p = aln_params(ctx, t)?;
        Ok(Box::new(AlnSampler::new(p, ctx.seed)?))
    }

    fn kim_params(ctx: &BuildContext, t: &toml::Table) -> Result<KimParams> {
        let p: KimParams = ctx.parse(t)?;
        check_k(ctx, p.num_train_timesteps)?;
        ctx.check_range("bins", p.bins, 1, p.num_train_timesteps)?;
        ctx.check_range("entropy_coef", p.entropy_coef, 0.0, 1e6)?;
        check_momentum(ctx, "momentum", p.momentum)?;
        check_lr(ctx, p.lr)?;
        Ok(p)
    }
    fn validate_kim(ctx: &BuildContext, t: &toml::Table) -> Result<()> {
        kim_params(ctx, t).map(|_| ())
    }
    fn build_kim(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn TimestepSampler>> {
        Ok(Box::new(KimSampler::new(kim_params(ctx, t)?)?))
    }

    fn validate_uniform_ep(ctx: &BuildContext, t: &toml::Table) -> Result<()> {
        ctx.parse::<UniformEpisodeParams>(t).map(|_| ())
    }
    fn build_uniform_ep(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn EpisodeSampler>> {
        ctx.parse::<UniformEpisodeParams>(t)?;
        Ok(Box::new(UniformEpisodes::default()))
    }

    fn reweight_params(ctx: &BuildContext, t: &toml::Table) -> Result<AlnReweightParams> {
        let p: AlnReweightParams = ctx.parse(t)?;
        ctx.check_range("alpha_max", p.alpha_max, 0.0, 1.0)?;
        ctx.check_range("alpha_min", p.alpha_min, 0.0, p.alpha_max)?;
        ctx.check_range("floor", p.floor, 1e-12, 1.0)?;
        check_k(ctx, p.num_train_timesteps)?;
        check_momentum(ctx, "reward_momentum", p.reward_momentum)?;
        Ok(p)
    }
    fn validate_reweight(ctx: &BuildContext, t: &toml::Table) -> Result<()> {
        reweight_params(ctx, t).map(|_| ())
    }
    fn build_reweight(ctx: &BuildContext, t: &toml::Table) -> Result<Box<dyn EpisodeSampler>> {
        Ok(Box::new(AlnReweight::new(reweight_params(ctx, t)?)))
    }

    vadf_api::inventory::submit! { PluginEntry {
        name: "uniform",
        description: "k ~ U{0..K-1} (Diffusion Policy's training)",
        validate: validate_uniform,
        build: Constructor::TimestepSampler(build_uniform),
    } }
    vadf_api::inventory::submit! { PluginEntry {
        name: "importance",
        description: "static q*(k) ∝ β²/(2α(1−ᾱ)) from the β schedule",
        validate: validate_importance,
        build: Constructor::TimestepSampler(build_importance),
    } }
    vadf_api::inventory::submit! { PluginEntry {
        name: "aln",
        description: "ALN learned timestep sampler (MLP π(k), REINFORCE, entropy bonus)",
        validate: validate_aln,
        build: Constructor::TimestepSampler(build_aln),
    } }
    vadf_api::inventory::submit! { PluginEntry {
        name: "min-snr",
        description: "uniform k with Min-SNR-γ loss weights (Hang et al. 2023)",
        validate: validate_min_snr,
        build: Constructor::TimestepSampler(build_min_snr),
    } }
    vadf_api::inventory::submit! { PluginEntry {
        name: "kim",
        description: "π over bands of k by policy gradient on the loss-decrease rate (Kim et al. 2025)",
        validate: validate_kim,
        build: Constructor::TimestepSampler(build_kim),
    } }
    vadf_api::inventory::submit! { PluginEntry {
        name: "uniform",
        description: "episodes ∝ their window count (DP's uniform window sampling)",
        validate: validate_uniform_ep,
        build: Constructor::EpisodeSampler(build_uniform_ep),
    } }
    vadf_api::inventory::submit! { PluginEntry {
        name: "aln-reweight",
        description: "ALN per-trajectory hard-sample re-weighting (EMA of batch reward, cosine α)",
        validate: validate_reweight,
        build: Constructor::EpisodeSampler(build_reweight),
    } }
}
