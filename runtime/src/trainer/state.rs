//! Checkpointing a run: everything needed to continue it exactly (weights,
//! EMA, optimiser moments, sampler states, the RNG), and resuming from it.
use std::path::Path;

use tch::Tensor;
use vadf_api::ComponentState;

use super::Trainer;
use crate::checkpoint::{
    self, read_normalizers, read_trainer_state, strip_prefix, CheckpointData, TrainerState,
};
use crate::error::{Result, RuntimeError};

fn component_tensors(
    prefix: &str,
    st: ComponentState,
) -> (serde_json::Value, Vec<(String, Tensor)>) {
    let t = st
        .tensors
        .into_iter()
        .map(|(n, t)| (format!("{prefix}.{n}"), t))
        .collect();
    (st.json, t)
}

impl Trainer {
    /// Writes a checkpoint of the current state to `dir`.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<()> {
        let mut tensors = self.opt.state_tensors("optimizer.");
        let (ts_json, ts_t) = component_tensors(
            "timestep_sampler",
            self.parts.timestep_sampler.save_state()?,
        );
        let (ep_json, ep_t) =
            component_tensors("episode_sampler", self.parts.episode_sampler.save_state()?);
        tensors.extend(ts_t);
        tensors.extend(ep_t);
        let state = TrainerState {
            step: self.step,
            total_steps: self.opts.steps,
            seed: self.opts.seed,
            rng: self.rng.clone(),
            optimizer_step: self.opt.step_count(),
            ema_step: self.ema.as_ref().map(|e| e.step_count()),
            timestep_sampler: ts_json,
            episode_sampler: ep_json,
            n_train_episodes: self.train_eps.len(),
        };
        checkpoint::write_checkpoint(
            dir,
            &CheckpointData {
                model: self.parts.denoiser.var_store(),
                ema: self.ema.as_ref().map(|e| e.tensors()),
                normalizers: &self.norms,
                config: &self.run.config_toml,
                trainer: Some((state, tensors)),
            },
        )
    }

    /// Restores this run from the checkpoint in `dir` (`run.resume`).
    pub(super) fn restore(&mut self, dir: &Path) -> Result<()> {
        let ck = read_normalizers(dir)?;
        if ck.dims != self.norms.dims {
            return Err(RuntimeError::resume(
                dir,
                format!(
                    "the checkpoint's policy dims {:?} differ from this run's {:?}",
                    ck.dims, self.norms.dims
                ),
            ));
        }
        if ck != self.norms {
            return Err(RuntimeError::resume(
                dir,
                "the checkpoint's normalisers differ from the ones fitted on this \
                 run's training data; resume needs the same dataset, val_ratio and seed",
            ));
        }
        let (state, tensors) = read_trainer_state(dir)?;
        if state.n_train_episodes != self.train_eps.len() || state.seed != self.opts.seed {
            return Err(RuntimeError::resume(
                dir,
                format!(
                    "trained on {} episodes with seed {}, this run has {} with seed {}",
                    state.n_train_episodes,
                    state.seed,
                    self.train_eps.len(),
                    self.opts.seed
                ),
            ));
        }
        checkpoint::load_weights(
            dir,
            self.parts.denoiser.var_store_mut(),
            checkpoint::Weights::Model,
        )?;
        // the optimiser holds shallow copies of the variables, so it sees the loaded weights
        let opt_t = strip_prefix(&tensors, "optimizer");
        self.opt
            .load_state(state.optimizer_step, &opt_t, "")
            .map_err(vadf_api::VadfError::from)?;
        self.restore_ema(dir, state.ema_step)?;
        self.parts.timestep_sampler.load_state(&ComponentState {
            json: state.timestep_sampler.clone(),
            tensors: strip_prefix(&tensors, "timestep_sampler"),
        })?;
        self.parts.episode_sampler.load_state(&ComponentState {
            json: state.episode_sampler.clone(),
            tensors: strip_prefix(&tensors, "episode_sampler"),
        })?;
        self.rng = state.rng;
        self.step = state.step;
        if state.total_steps != self.opts.steps {
            tracing::warn!(
                "resuming a run planned for {} steps with steps = {}: the lr schedule and \
                 annealing follow the new total",
                state.total_steps,
                self.opts.steps
            );
        }
        Ok(())
    }

    /// The EMA weights, when the run and the checkpoint both have them.
    fn restore_ema(&mut self, dir: &Path, ema_step: Option<u64>) -> Result<()> {
        match (&mut self.ema, ema_step) {
            (Some(ema), Some(s)) => {
                let t = checkpoint::read_ema(dir)?;
                ema.load(s, &t)?;
            }
            (None, None) => {}
            (Some(_), None) => {
                return Err(RuntimeError::resume(
                    dir,
                    "the checkpoint was trained without EMA but this run enables it (train.ema.enabled)",
                ))
            }
            (None, Some(_)) => {
                return Err(RuntimeError::resume(
                    dir,
                    "the checkpoint was trained with EMA but this run disables it (train.ema.enabled)",
                ))
            }
        }
        Ok(())
    }
}
