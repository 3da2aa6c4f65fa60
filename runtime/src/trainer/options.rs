//! `[train]`: the trainer's options, their range checks and the learning-rate schedule.
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::ema::EmaOptions;
use crate::error::{Result, RuntimeError};

/// Training options: the `[train]` table of a run config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainOptions {
    /// Optimiser steps.
    pub steps: usize,
    /// Samples per batch (DP: 256).
    pub batch_size: usize,
    /// Peak learning rate (DP: 1e-4).
    pub lr: f64,
    /// AdamW decoupled weight decay (DP-C: 1e-6).
    pub weight_decay: f64,
    /// Which variables get weight decay: `all` (DP-C) or `matrices`
    /// (DP-T's `get_optim_groups`: variables of rank ≥ 2 except position
    /// embeddings, i.e. no decay on biases, norms, `pos_emb`).
    pub weight_decay_on: DecayOn,
    /// AdamW (β₁, β₂) (DP-C: (0.95, 0.999)).
    pub betas: [f64; 2],
    /// AdamW ε.
    pub eps: f64,
    /// Linear warm-up steps of the cosine schedule (DP: 500).
    pub warmup_steps: usize,
    /// Clip the global gradient norm to this value; none by default.
    pub grad_clip: Option<f64>,
    /// EMA of the weights.
    pub ema: EmaOptions,
    /// Fraction of episodes held out for validation (DP: 0.02).
    pub val_ratio: f64,
    /// Validation loss every this many steps (0: only at the end).
    pub val_every: usize,
    /// At most this many validation windows (a fixed, seeded subset).
    pub val_max_windows: usize,
    /// Checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: usize,
    /// Metrics line every this many steps.
    pub log_every: usize,
    /// Run seed: data split, batches, noise.
    pub seed: u64,
    /// Show a progress bar (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    /// Also write every metrics line as TensorBoard events
    /// (`events.out.tfevents.*` in the run directory; default true).
    pub tensorboard: bool,
    /// Data parallel (under torchrun): how long a rank waits for the others,
    /// at the start and in every collective, before failing (seconds).
    pub dist_timeout_s: f64,
    /// The timestep sampler's component table; built by the config
    /// composition, not read by the trainer.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub timestep_sampler: Option<toml::Table>,
    /// The episode sampler's component table; built by the config composition.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub episode_sampler: Option<toml::Table>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            steps: 1000,
            batch_size: 256,
            lr: 1e-4,
            weight_decay: 1e-6,
            weight_decay_on: DecayOn::All,
            betas: [0.95, 0.999],
            eps: 1e-8,
            warmup_steps: 500,
            grad_clip: None,
            ema: EmaOptions::default(),
            val_ratio: 0.02,
            val_every: 100,
            val_max_windows: 2048,
            checkpoint_every: 0,
            log_every: 10,
            seed: 42,
            progress: true,
            tensorboard: true,
            dist_timeout_s: 300.0,
            timestep_sampler: None,
            episode_sampler: None,
        }
    }
}

/// Which variables AdamW decays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DecayOn {
    /// Every trainable variable (Diffusion Policy's U-Net setting).
    #[default]
    All,
    /// Variables of rank ≥ 2 whose name does not end in `pos_emb`
    /// (Diffusion Policy's transformer setting).
    Matrices,
}

impl DecayOn {
    /// Whether the variable `name` gets weight decay.
    pub fn applies(self, name: &str, t: &Tensor) -> bool {
        match self {
            DecayOn::All => true,
            DecayOn::Matrices => t.dim() >= 2 && !name.ends_with("pos_emb"),
        }
    }
}

impl TrainOptions {
    /// Range checks; errors name the `[train]` key.
    pub fn validate(&self) -> Result<()> {
        let bad = |k: &str, m: String| RuntimeError::invalid(format!("train.{k}"), m);
        if self.steps == 0 {
            return Err(bad("steps", "must be at least 1".into()));
        }
        if self.batch_size == 0 {
            return Err(bad("batch_size", "must be at least 1".into()));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(bad("lr", format!("{} must be positive", self.lr)));
        }
        if !(self.weight_decay >= 0.0) {
            return Err(bad(
                "weight_decay",
                format!("{} must be >= 0", self.weight_decay),
            ));
        }
        for (i, b) in self.betas.iter().enumerate() {
            if !(0.0..1.0).contains(b) {
                return Err(bad("betas", format!("betas[{i}] = {b} must lie in [0, 1)")));
            }
        }
        if !(self.dist_timeout_s > 0.0 && self.dist_timeout_s.is_finite()) {
            return Err(bad(
                "dist_timeout_s",
                format!(
                    "{} must be a positive number of seconds",
                    self.dist_timeout_s
                ),
            ));
        }
        if !(0.0..1.0).contains(&self.val_ratio) {
            return Err(bad(
                "val_ratio",
                format!("{} must lie in [0, 1)", self.val_ratio),
            ));
        }
        if let Some(c) = self.grad_clip {
            if !(c > 0.0) {
                return Err(bad("grad_clip", format!("{c} must be positive")));
            }
        }
        if self.log_every == 0 {
            return Err(bad("log_every", "must be at least 1".into()));
        }
        let e = &self.ema;
        if !(0.0 <= e.min_value && e.min_value <= e.max_value && e.max_value <= 1.0) {
            return Err(bad("ema", "need 0 <= min_value <= max_value <= 1".into()));
        }
        if !(e.inv_gamma > 0.0) {
            return Err(bad("ema.inv_gamma", "must be positive".into()));
        }
        Ok(())
    }
}

/// diffusers' `get_cosine_schedule_with_warmup` (0.5 cycles) as a factor of
/// the peak lr at optimiser step `step` (0-based: the first step uses factor 0
/// when there is a warm-up, as DP's LambdaLR does).
pub fn lr_factor(step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn lr_schedule_matches_diffusers() {
        assert_eq!(lr_factor(0, 10, 110), 0.0);
        assert!((lr_factor(5, 10, 110) - 0.5).abs() < 1e-12);
        assert!((lr_factor(10, 10, 110) - 1.0).abs() < 1e-12);
        assert!((lr_factor(60, 10, 110) - 0.5).abs() < 1e-12);
        assert!(lr_factor(110, 10, 110).abs() < 1e-12);
        assert_eq!(lr_factor(0, 0, 10), 1.0);
    }

    #[test]
    fn options_parse_from_toml_and_reject_unknown_keys() {
        let o: TrainOptions = toml::from_str(
            "steps = 5\nbatch_size = 4\ngrad_clip = 1.0\n[ema]\npower = 0.5\n[timestep_sampler]\nkind = \"aln\"\n",
        )
        .unwrap();
        assert_eq!(o.steps, 5);
        assert_eq!(o.ema.power, 0.5);
        assert_eq!(o.ema.max_value, 0.9999);
        assert_eq!(o.lr, 1e-4);
        assert_eq!(o.betas, [0.95, 0.999]);
        assert_eq!(o.weight_decay_on, DecayOn::All);
        let t: TrainOptions = toml::from_str("weight_decay_on = \"matrices\"").unwrap();
        assert_eq!(t.weight_decay_on, DecayOn::Matrices);
        let z = Tensor::zeros([3, 4], (Kind::Float, Device::Cpu));
        assert!(DecayOn::Matrices.applies("decoder.layers.0.linear1.weight", &z));
        assert!(!DecayOn::Matrices.applies("pos_emb", &z.unsqueeze(0)));
        assert!(!DecayOn::Matrices.applies("ln_f.weight", &z.get(0)));
        o.validate().unwrap();
        let e = toml::from_str::<TrainOptions>("stepz = 5")
            .unwrap_err()
            .to_string();
        assert!(e.contains("stepz"), "{e}");
        let bad = TrainOptions {
            val_ratio: 1.5,
            ..Default::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("val_ratio"));
    }
}
