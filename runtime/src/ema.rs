//! Exponential moving average of the weights, as Diffusion Policy's `EMAModel`.
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Tensor};

use crate::error::{Result, RuntimeError};

/// EMA settings (`[train.ema]`); defaults are Diffusion Policy's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EmaOptions {
    /// Keep an EMA copy at all.
    pub enabled: bool,
    /// Warm-up power (0.75).
    pub power: f64,
    /// Inverse multiplicative factor of the warm-up (1).
    pub inv_gamma: f64,
    /// Smallest decay (0).
    pub min_value: f64,
    /// Largest decay (0.9999).
    pub max_value: f64,
    /// Optimiser steps before averaging starts (0).
    pub update_after_step: u64,
}

impl Default for EmaOptions {
    fn default() -> Self {
        EmaOptions {
            enabled: true,
            power: 0.75,
            inv_gamma: 1.0,
            min_value: 0.0,
            max_value: 0.9999,
            update_after_step: 0,
        }
    }
}

impl EmaOptions {
    /// DP's `get_decay(optimization_step)`: with `s = max(0, step − update_after_step − 1)`,
    /// 0 when `s = 0`, else `1 − (1 + s/inv_gamma)^−power` clamped to `[min, max]`.
    pub fn decay(&self, optimization_step: u64) -> f64 {
        let s = optimization_step.saturating_sub(self.update_after_step + 1);
        if s == 0 {
            return 0.0;
        }
        let v = 1.0 - (1.0 + s as f64 / self.inv_gamma).powf(-self.power);
        v.clamp(self.min_value, self.max_value)
    }
}

/// The averaged weights: a second set of variables with the model's names
/// (a shadow VarStore), updated after every optimiser step. Trainable
/// variables are averaged; buffers (non-trainable variables) are copied, as
/// DP does for parameters without gradients.
#[derive(Debug)]
pub struct Ema {
    /// Settings.
    pub options: EmaOptions,
    step: u64,
    names: Vec<String>,
    shadow: Vec<Tensor>,
    trainable: Vec<bool>,
}

impl Ema {
    /// Starts from a copy of the model's current weights.
    pub fn new(model: &VarStore, options: EmaOptions) -> Self {
        let mut vars: Vec<(String, Tensor)> = model.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let trainable = vars.iter().map(|(_, t)| t.requires_grad()).collect();
        let shadow = vars.iter().map(|(_, t)| t.detach().copy()).collect();
        let names = vars.into_iter().map(|(n, _)| n).collect();
        Ema {
            options,
            step: 0,
            names,
            shadow,
            trainable,
        }
    }

    /// Updates applied so far (DP's `optimization_step`).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One EMA step from the model's current weights; returns the decay used.
    pub fn update(&mut self, model: &VarStore) -> Result<f64> {
        let decay = self.options.decay(self.step);
        let vars = model.variables();
        tch::no_grad(|| -> Result<()> {
            for ((name, ema), &tr) in self.names.iter().zip(&mut self.shadow).zip(&self.trainable) {
                let p = vars.get(name).ok_or_else(|| {
                    RuntimeError::invalid("EMA", format!("the model lost variable `{name}`"))
                })?;
                if tr {
                    // decay · ema + (1 − decay) · p, in place (DP's mul_ then add_)
                    let _ = ema.f_lerp_(p, 1.0 - decay)?;
                } else {
                    ema.copy_(p);
                }
            }
            Ok(())
        })?;
        self.step += 1;
        Ok(decay)
    }

    /// The averaged weights, named like the model's variables.
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        self.names
            .iter()
            .cloned()
            .zip(self.shadow.iter().map(|t| t.shallow_clone()))
            .collect()
    }

    /// Restores averaged weights and the step count (names and shapes must match).
    pub fn load(&mut self, step: u64, tensors: &[(String, Tensor)]) -> Result<()> {
        for (name, ema) in self.names.iter().zip(&mut self.shadow) {
            let t = tensors
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| t)
                .ok_or_else(|| {
                    RuntimeError::invalid(
                        "ema.safetensors",
                        format!("tensor `{name}` is missing; the checkpoint is of another model"),
                    )
                })?;
            if t.size() != ema.size() {
                return Err(RuntimeError::shape(
                    format!("ema.safetensors: `{name}`"),
                    format!("{:?} (the model's)", ema.size()),
                    format!("{:?}", t.size()),
                ));
            }
            tch::no_grad(|| ema.copy_(t));
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device, Kind};

    #[test]
    fn decay_follows_dp() {
        let o = EmaOptions::default();
        assert_eq!(o.decay(0), 0.0);
        assert_eq!(o.decay(1), 0.0);
        // step 2 → s = 1: 1 − 2^−0.75
        assert!((o.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-15);
        assert!((o.decay(101) - (1.0 - 101f64.powf(-0.75))).abs() < 1e-15);
        assert_eq!(o.decay(100_000_000), 0.9999);
        let late = EmaOptions {
            update_after_step: 10,
            ..o
        };
        assert_eq!(late.decay(11), 0.0);
        assert!(late.decay(12) > 0.0);
    }

    #[test]
    fn ema_averages_trainable_and_copies_buffers() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut w = vs.root().zeros("w", &[3]);
        let mut b = vs.root().zeros_no_train("b", &[1]);
        let mut ema = Ema::new(&vs, EmaOptions::default());
        let mut expect = 0.0f64;
        for i in 0..5u64 {
            tch::no_grad(|| {
                w.copy_(&Tensor::full(
                    [3],
                    (i + 1) as f64,
                    (Kind::Float, Device::Cpu),
                ));
                b.copy_(&Tensor::full([1], -(i as f64), (Kind::Float, Device::Cpu)));
            });
            let d = ema.update(&vs).unwrap();
            expect = d * expect + (1.0 - d) * (i + 1) as f64;
        }
        let t = ema.tensors();
        let wv = t
            .iter()
            .find(|(n, _)| n == "w")
            .unwrap()
            .1
            .double_value(&[0]);
        let bv = t
            .iter()
            .find(|(n, _)| n == "b")
            .unwrap()
            .1
            .double_value(&[0]);
        assert!((wv - expect).abs() < 1e-5, "{wv} vs {expect}");
        assert!(wv < 5.0 && wv > 1.0);
        assert_eq!(bv, -4.0);
        assert_eq!(ema.step_count(), 5);
    }
}
