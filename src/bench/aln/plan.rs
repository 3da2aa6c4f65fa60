//! What `vadf bench aln` runs besides the config: the arms, the training
//! seeds, the step budget, the evaluation cadence M and episodes, the target
//! success and the λ sweep. Two presets, [`BenchPlan::full`] (the default)
//! and [`BenchPlan::quick`] (`--quick`); every field can be overridden.
use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};

use super::arms::{all_arms, BASELINE};

/// The bench's plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchPlan {
    /// Arm names ([`super::arms::ArmBase::arm`]), `uniform` among them.
    pub arms: Vec<String>,
    /// Training seeds per arm: the config's seed, +1, …
    pub seeds: usize,
    /// Optimiser steps per run (`None`: the config's `train.steps`).
    pub steps: Option<usize>,
    /// Evaluate every this many steps (checkpoints at M, 2M, …, and the last step).
    pub eval_every: usize,
    /// Episodes per schedule and checkpoint (`None`: the config's `[eval] episodes`).
    pub episodes: Option<usize>,
    /// Success rate whose first crossing "steps to target" reports.
    pub target_success: f64,
    /// λ values of the sweep that picks `aln-best` (ALN, reduction `mean`).
    pub lambdas: Vec<f64>,
    /// Training seed of the sweep, none of the evaluation's training seeds.
    pub sweep_seed: u64,
}

impl BenchPlan {
    /// The default: every arm, 3 seeds, the config's steps and episodes,
    /// evaluation every 300 steps, target 80 %, λ ∈ {0.1, 1, 10} swept on seed 100.
    pub fn full() -> Self {
        BenchPlan {
            arms: all_arms(),
            seeds: 3,
            steps: None,
            eval_every: 300,
            episodes: None,
            target_success: 0.8,
            lambdas: vec![0.1, 1.0, 10.0],
            sweep_seed: 100,
        }
    }

    /// `--quick`: uniform, the three ALN arms and ALN + re-weighting, 3
    /// seeds × 200 steps, evaluated every 100 steps on 6 episodes (a smoke
    /// run of the whole pipeline: too short for the policy to succeed).
    pub fn quick() -> Self {
        BenchPlan {
            arms: ["uniform", "aln-mean", "aln-sum", "aln-best", "aln-mean+rw"]
                .map(String::from)
                .to_vec(),
            steps: Some(200),
            eval_every: 100,
            episodes: Some(6),
            ..Self::full()
        }
    }

    /// The training seeds from the config's `first`.
    pub fn training_seeds(&self, first: u64) -> Vec<u64> {
        (0..self.seeds as u64).map(|i| first + i).collect()
    }

    /// Refuses a plan the bench cannot run (`first`: the config's seed).
    pub fn check(&self, first: u64) -> Result<()> {
        let bad = |key: &str, m: String| Err(VadfError::invalid(key, m));
        if self.seeds == 0 {
            return bad("--seeds", "must be at least 1".into());
        }
        if self.eval_every == 0 {
            return bad("--eval-every", "must be at least 1".into());
        }
        if let Some(s) = self.steps {
            if s < self.eval_every {
                return bad(
                    "--steps",
                    format!(
                        "{s} is below --eval-every {}: no checkpoint to evaluate",
                        self.eval_every
                    ),
                );
            }
        }
        if self.episodes == Some(0) {
            return bad("--episodes", "must be at least 1".into());
        }
        if !(self.target_success > 0.0 && self.target_success <= 1.0) {
            return bad(
                "--target-success",
                format!("{} is out of range; valid: (0, 1]", self.target_success),
            );
        }
        if let Some(l) = self.lambdas.iter().find(|l| !(**l > 0.0 && l.is_finite())) {
            return bad("--lambdas", format!("{l} must be a positive number"));
        }
        if !self.arms.iter().any(|a| a == BASELINE) {
            return bad(
                "--arms",
                format!("every arm is compared with `{BASELINE}`; include it"),
            );
        }
        if let Some(a) = self
            .arms
            .iter()
            .enumerate()
            .find(|(i, a)| self.arms[..*i].contains(a))
        {
            return bad("--arms", format!("`{}` is listed twice", a.1));
        }
        if self.arms.iter().any(|a| a.starts_with("aln-best")) && self.lambdas.is_empty() {
            return bad(
                "--lambdas",
                "`aln-best` needs at least one λ to sweep".into(),
            );
        }
        if self.training_seeds(first).contains(&self.sweep_seed) {
            return bad(
                "--sweep-seed",
                format!(
                    "{} is one of the training seeds {first}..{}; the λ sweep must run on another",
                    self.sweep_seed,
                    first + self.seeds as u64
                ),
            );
        }
        Ok(())
    }

    /// Whether the plan needs the λ sweep.
    pub fn needs_sweep(&self) -> bool {
        self.arms.iter().any(|a| a.starts_with("aln-best"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_presets_pass_and_bad_plans_are_named() {
        BenchPlan::full().check(0).unwrap();
        BenchPlan::quick().check(0).unwrap();
        assert_eq!(BenchPlan::full().arms.len(), 14);
        let err = |f: &dyn Fn(&mut BenchPlan)| {
            let mut p = BenchPlan::quick();
            f(&mut p);
            p.check(0).unwrap_err().to_string()
        };
        assert!(err(&|p| p.seeds = 0).contains("--seeds"));
        assert!(err(&|p| p.steps = Some(50)).contains("no checkpoint"));
        assert!(err(&|p| p.target_success = 1.5).contains("--target-success"));
        assert!(err(&|p| p.lambdas = vec![0.0]).contains("--lambdas"));
        assert!(err(&|p| p.lambdas.clear()).contains("aln-best"));
        assert!(err(&|p| p.arms.retain(|a| a != "uniform")).contains("include it"));
        assert!(err(&|p| p.arms.push("aln-sum".into())).contains("twice"));
        assert!(err(&|p| p.sweep_seed = 2).contains("--sweep-seed"));
    }
}
