//! Adam / AdamW written out in tensor ops, with the exact update of
//! `torch.optim.AdamW` (decoupled weight decay, bias correction,
//! `denom = sqrt(v)/sqrt(1−β₂ᵗ) + ε`). tch's optimiser wrapper hides its
//! moment buffers, so a checkpoint could not restore it; this one exposes
//! them, which makes resumed training continue exactly.
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Tensor};

use crate::{load_tensors, NnError};

/// Hyper-parameters of [`Adam`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// β₁.
    pub beta1: f64,
    /// β₂.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    /// Decoupled weight decay (0 gives plain Adam).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Adam(W) over the trainable variables of one VarStore, in name order.
#[derive(Debug)]
pub struct Adam {
    /// Hyper-parameters (the learning rate may be changed per step).
    pub config: AdamConfig,
    step: u64,
    names: Vec<String>,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    decay: Vec<bool>,
}

impl Adam {
    /// An optimiser over every trainable variable of `vs`.
    pub fn new(vs: &VarStore, config: AdamConfig) -> Self {
        Self::with_decay_filter(vs, config, |_, _| true)
    }

    /// Like [`Adam::new`], with weight decay only on the variables for which
    /// `decay(name, tensor)` is true (the others get none).
    pub fn with_decay_filter(
        vs: &VarStore,
        config: AdamConfig,
        decay: impl Fn(&str, &Tensor) -> bool,
    ) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let v = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let decay = vars.iter().map(|(n, t)| decay(n, t)).collect();
        let (names, params) = vars.into_iter().unzip();
        Adam {
            config,
            step: 0,
            names,
            params,
            m,
            v,
            decay,
        }
    }

    /// Optimiser steps taken.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// Sets the learning rate for the next steps.
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// Clears the gradients of every parameter.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// Global L2 norm of the gradients; when above `max_norm` every gradient
    /// is scaled by `max_norm / (norm + 1e-6)` (torch's `clip_grad_norm_`).
    /// Returns the norm before clipping as a 0-d tensor: nothing here waits
    /// for the device (torch's way too: the scale is clamped on the device),
    /// so a caller that does not read the norm keeps the step asynchronous.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> Tensor {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|p| p.grad())
                .filter(|g| g.defined())
                .collect();
            let Some(first) = grads.first() else {
                return Tensor::from(0.0);
            };
            let norms: Vec<Tensor> = grads
                .iter()
                .map(|g| g.to_kind(tch::Kind::Double).square().sum(tch::Kind::Double))
                .collect();
            let total = Tensor::stack(&norms, 0).sum(tch::Kind::Double).sqrt();
            let coef = (max_norm / (&total + 1e-6))
                .clamp_max(1.0)
                .to_kind(first.kind());
            for mut g in grads {
                let _ = g.f_mul_(&coef);
            }
            total
        })
    }

    /// One update from the current gradients (parameters without a gradient are skipped).
    pub fn step(&mut self) {
        self.step += 1;
        let c = self.config;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        let step_size = c.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        tch::no_grad(|| {
            for (((p, m), v), &decay) in self
                .params
                .iter_mut()
                .zip(&mut self.m)
                .zip(&mut self.v)
                .zip(&self.decay)
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                if decay && c.weight_decay != 0.0 {
                    let _ = p.f_mul_scalar_(1.0 - c.lr * c.weight_decay);
                }
                // torch's single-tensor AdamW in 7 passes over the tensor:
                // m ← lerp(m, g, 1 − β₁), v ← lerp(v, g², 1 − β₂) (= β₂ v + (1 − β₂) g²),
                // p ← p + m / d with d = −(√v / √bc₂ + ε) / step_size
                let _ = m.f_lerp_(&g, 1.0 - c.beta1);
                let _ = v.f_lerp_(&g.square(), 1.0 - c.beta2);
                if step_size == 0.0 {
                    // lr 0 (the schedule's first warm-up step): no move; d would be ±∞
                    continue;
                }
                let mut d = v.sqrt();
                let _ = d.f_mul_scalar_(-1.0 / (bc2_sqrt * step_size));
                let _ = d.f_add_scalar_(-c.eps / step_size);
                let _ = p.f_addcdiv_(m, &d);
            }
        });
    }

    /// Moment buffers as named tensors (`{prefix}m.{var}`, `{prefix}v.{var}`).
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.names.len());
        for (n, t) in self.names.iter().zip(&self.m) {
            out.push((format!("{prefix}m.{n}"), t.shallow_clone()));
        }
        for (n, t) in self.names.iter().zip(&self.v) {
            out.push((format!("{prefix}v.{n}"), t.shallow_clone()));
        }
        out
    }

    /// Restores the step count and the moment buffers saved by
    /// [`Adam::state_tensors`] from the tensors named `{prefix}*` (others are
    /// ignored); a missing, unexpected or mis-shaped buffer is an error
    /// naming it, and then nothing is restored.
    pub fn load_state(
        &mut self,
        step: u64,
        tensors: &[(String, Tensor)],
        prefix: &str,
    ) -> Result<(), NnError> {
        let targets = self.state_tensors(prefix);
        load_tensors(&targets, tensors, |n| !n.starts_with(prefix)).map_err(|e| match e {
            NnError::Weights(r) => NnError::OptimizerState(r),
            other => other,
        })?;
        self.step = step;
        Ok(())
    }
}
