//! Checkpoint directories, written atomically.
//!
//! ```text
//! <dir>/model.safetensors          the model's variables
//! <dir>/ema.safetensors            EMA weights (when EMA is enabled)
//! <dir>/normalizer.json            obs and action LinearNormalizer + PolicyDims
//! <dir>/config.toml                the resolved run config, as the caller gave it
//! <dir>/trainer_state.json         step, RNG state, optimiser step, EMA step, sampler JSON states
//! <dir>/trainer_state.safetensors  optimiser moments and sampler tensors
//! ```
//!
//! The directory is first written next to the target (`.<name>.tmp-<pid>`),
//! every file fsynced, then renamed into place; an existing target is moved
//! aside first and removed after the rename, so at every instant either the
//! old or the new complete checkpoint is on disk.
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Tensor};
use vadf_api::{rng::Rng, PolicyDims};

use crate::data::LinearNormalizer;
use crate::error::{Result, RuntimeError};
/// The tensors under `prefix.`, the prefix removed (the trainer state's parts).
pub use vadf_nn::strip_prefix;

/// File names inside a checkpoint directory.
pub mod files {
    /// Model weights.
    pub const MODEL: &str = "model.safetensors";
    /// EMA weights.
    pub const EMA: &str = "ema.safetensors";
    /// Normalisers and dims.
    pub const NORMALIZER: &str = "normalizer.json";
    /// The resolved config.
    pub const CONFIG: &str = "config.toml";
    /// Trainer state (JSON part).
    pub const TRAINER_JSON: &str = "trainer_state.json";
    /// Trainer state (tensor part).
    pub const TRAINER_TENSORS: &str = "trainer_state.safetensors";
}

/// The data normalisers of a policy and the shapes they belong to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalizers {
    /// Low-dimensional observation state.
    pub obs: LinearNormalizer,
    /// Actions.
    pub action: LinearNormalizer,
    /// The policy's shapes.
    pub dims: PolicyDims,
}

/// Which weights to load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Weights {
    /// The EMA weights (what Diffusion Policy evaluates).
    #[default]
    Ema,
    /// The raw model weights.
    Model,
}

/// Everything the trainer needs besides the weights to continue exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerState {
    /// Optimiser steps done.
    pub step: usize,
    /// Steps the run was planned for.
    pub total_steps: usize,
    /// Run seed.
    pub seed: u64,
    /// The training RNG, exactly where it stood.
    pub rng: Rng,
    /// Optimiser step count (its moments are in the tensor file as `optimizer.*`).
    pub optimizer_step: u64,
    /// EMA step count, when EMA is on.
    pub ema_step: Option<u64>,
    /// Timestep sampler JSON state (tensors as `timestep_sampler.*`).
    pub timestep_sampler: serde_json::Value,
    /// Episode sampler JSON state (tensors as `episode_sampler.*`).
    pub episode_sampler: serde_json::Value,
    /// Number of training episodes (guards against resuming on other data).
    pub n_train_episodes: usize,
}

/// What one checkpoint holds, borrowed from the trainer.
pub struct CheckpointData<'a> {
    /// The model.
    pub model: &'a VarStore,
    /// EMA weights, when EMA is on.
    pub ema: Option<Vec<(String, Tensor)>>,
    /// Normalisers and dims.
    pub normalizers: &'a Normalizers,
    /// The resolved run config (TOML text).
    pub config: &'a str,
    /// Trainer state and its tensors (absent for exported policies).
    pub trainer: Option<(TrainerState, Vec<(String, Tensor)>)>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RuntimeError + '_ {
    move |e| RuntimeError::io(path, e)
}

fn fsync(path: &Path) -> Result<()> {
    fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

fn write_tensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let cpu: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| {
            (
                n.clone(),
                t.detach().to_device(tch::Device::Cpu).contiguous(),
            )
        })
        .collect();
    Tensor::write_safetensors(&cpu, path).map_err(|e| {
        RuntimeError::invalid(path.display().to_string(), format!("cannot write: {e}"))
    })?;
    fsync(path)
}

fn write_text(path: &Path, text: &str) -> Result<()> {
    fs::write(path, text).map_err(io(path))?;
    fsync(path)
}

fn sorted_vars(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Writes a checkpoint directory atomically (see the module docs).
pub fn write_checkpoint(dir: &Path, data: &CheckpointData) -> Result<()> {
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(io(parent))?;
    let name = dir
        .file_name()
        .ok_or_else(|| {
            RuntimeError::invalid("checkpoint path", format!("{} has no name", dir.display()))
        })?
        .to_string_lossy()
        .to_string();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir(&tmp).map_err(io(&tmp))?;
    let res = (|| -> Result<()> {
        write_tensors(&tmp.join(files::MODEL), &sorted_vars(data.model))?;
        if let Some(ema) = &data.ema {
            write_tensors(&tmp.join(files::EMA), ema)?;
        }
        let norm = serde_json::to_string_pretty(data.normalizers)
            .map_err(|e| RuntimeError::invalid("normalizer.json", e.to_string()))?;
        write_text(&tmp.join(files::NORMALIZER), &norm)?;
        write_text(&tmp.join(files::CONFIG), data.config)?;
        if let Some((state, tensors)) = &data.trainer {
            let js = serde_json::to_string_pretty(state)
                .map_err(|e| RuntimeError::invalid("trainer_state.json", e.to_string()))?;
            write_text(&tmp.join(files::TRAINER_JSON), &js)?;
            write_tensors(&tmp.join(files::TRAINER_TENSORS), tensors)?;
        }
        fsync(&tmp)?;
        Ok(())
    })();
    if let Err(e) = res {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let old = parent.join(format!(".{name}.old-{}", std::process::id()));
    let had_old = dir.exists();
    if had_old {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        fs::rename(dir, &old).map_err(io(dir))?;
    }
    fs::rename(&tmp, dir).map_err(io(dir))?;
    if had_old {
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    fsync(parent)?;
    Ok(())
}

fn need(dir: &Path, file: &str) -> Result<PathBuf> {
    let p = dir.join(file);
    if !p.is_file() {
        return Err(RuntimeError::invalid(
            "checkpoint",
            format!(
                "{} is missing; {} is not a complete vadf checkpoint directory",
                p.display(),
                dir.display()
            ),
        ));
    }
    Ok(p)
}

/// Reads a safetensors file as named tensors.
pub fn read_tensors(path: &Path) -> Result<Vec<(String, Tensor)>> {
    Tensor::read_safetensors(path).map_err(|e| {
        RuntimeError::invalid(
            path.display().to_string(),
            format!("not a readable safetensors file (corrupt or truncated?): {e}"),
        )
    })
}

/// Copies `tensors` into `vs` with vadf-nn's strict loader (exactly the same
/// names and shapes, convertible dtypes); errors name `file` and every
/// offending tensor as `source_name` spells it.
pub fn load_strict(
    vs: &mut VarStore,
    tensors: &[(String, Tensor)],
    file: &str,
    source_name: &dyn Fn(&str) -> String,
) -> Result<()> {
    vadf_nn::load_strict(vs, tensors, |_| false)
        .map(|_| ())
        .map_err(|e| match e.map_names(source_name) {
            vadf_nn::NnError::Weights(r) => RuntimeError::invalid(
                file,
                format!("{r}; the weights are of another network or config"),
            ),
            other => RuntimeError::Api(other.into()),
        })
}

/// Loads the chosen weights of a checkpoint into `vs` (strict names and shapes).
pub fn load_weights(dir: &Path, vs: &mut VarStore, which: Weights) -> Result<()> {
    let file = match which {
        Weights::Ema => {
            let p = dir.join(files::EMA);
            if !p.is_file() {
                return Err(RuntimeError::invalid(
                    "checkpoint",
                    format!(
                        "{} is missing (trained without EMA?); load the model weights instead",
                        p.display()
                    ),
                ));
            }
            p
        }
        Weights::Model => need(dir, files::MODEL)?,
    };
    let t = read_tensors(&file)?;
    load_strict(vs, &t, &file.display().to_string(), &str::to_string)
}

/// The normalisers and dims of a checkpoint.
pub fn read_normalizers(dir: &Path) -> Result<Normalizers> {
    let p = need(dir, files::NORMALIZER)?;
    let s = fs::read_to_string(&p).map_err(io(&p))?;
    let n: Normalizers = serde_json::from_str(&s)
        .map_err(|e| RuntimeError::invalid(p.display().to_string(), e.to_string()))?;
    for (what, norm, dim) in [
        ("obs", &n.obs, n.dims.state_dim),
        ("action", &n.action, n.dims.action_dim),
    ] {
        if norm.dim() != dim || norm.offset.len() != dim {
            return Err(RuntimeError::shape(
                format!("{}: {what} normaliser", p.display()),
                format!("{dim} dimensions (dims)"),
                format!(
                    "{} scales / {} offsets",
                    norm.scale.len(),
                    norm.offset.len()
                ),
            ));
        }
    }
    Ok(n)
}

/// The resolved config the checkpoint was trained with.
pub fn read_config(dir: &Path) -> Result<String> {
    let p = need(dir, files::CONFIG)?;
    fs::read_to_string(&p).map_err(io(&p))
}

/// The trainer state and its tensors.
pub fn read_trainer_state(dir: &Path) -> Result<(TrainerState, Vec<(String, Tensor)>)> {
    let p = need(dir, files::TRAINER_JSON)?;
    let s = fs::read_to_string(&p).map_err(io(&p))?;
    let st: TrainerState = serde_json::from_str(&s)
        .map_err(|e| RuntimeError::invalid(p.display().to_string(), e.to_string()))?;
    let t = read_tensors(&need(dir, files::TRAINER_TENSORS)?)?;
    Ok((st, t))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device};

    fn model(h: i64) -> VarStore {
        let vs = VarStore::new(Device::Cpu);
        let _ = nn::linear(vs.root() / "a", 3, h, Default::default());
        let _ = nn::linear(vs.root() / "b", h, 2, Default::default());
        vs
    }

    fn norms() -> Normalizers {
        Normalizers {
            obs: LinearNormalizer::identity(3),
            action: LinearNormalizer::identity(2),
            dims: PolicyDims {
                state_dim: 3,
                action_dim: 2,
                horizon: 4,
                n_obs_steps: 2,
                n_action_steps: 2,
                image_size: None,
                n_points: None,
            },
        }
    }

    #[test]
    fn round_trip_and_overwrite_atomically() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        let a = model(4);
        let n = norms();
        let state = TrainerState {
            step: 7,
            total_steps: 10,
            seed: 1,
            rng: vadf_api::rng::seeded(3),
            optimizer_step: 7,
            ema_step: Some(7),
            timestep_sampler: serde_json::json!({"kind": "uniform"}),
            episode_sampler: serde_json::json!({}),
            n_train_episodes: 3,
        };
        let data = CheckpointData {
            model: &a,
            ema: Some(sorted_vars(&a)),
            normalizers: &n,
            config: "[train]\nsteps = 10\n",
            trainer: Some((
                state.clone(),
                vec![(
                    "optimizer.x".into(),
                    Tensor::ones([2], tch::kind::FLOAT_CPU),
                )],
            )),
        };
        write_checkpoint(&dir, &data).unwrap();
        write_checkpoint(&dir, &data).unwrap(); // over an existing one
        let left: Vec<_> = fs::read_dir(d.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "no temp or old dirs left behind");
        let mut b = model(4);
        load_weights(&dir, &mut b, Weights::Model).unwrap();
        load_weights(&dir, &mut b, Weights::Ema).unwrap();
        for (name, t) in sorted_vars(&a) {
            assert!(t.equal(&b.variables()[&name]), "{name}");
        }
        assert_eq!(read_normalizers(&dir).unwrap(), n);
        assert_eq!(read_config(&dir).unwrap(), "[train]\nsteps = 10\n");
        let (s, t) = read_trainer_state(&dir).unwrap();
        assert_eq!(s.step, 7);
        use rand::RngCore;
        assert_eq!(s.rng.clone().next_u64(), state.rng.clone().next_u64());
        assert_eq!(strip_prefix(&t, "optimizer")[0].0, "x");
    }

    #[test]
    fn mismatched_and_corrupt_checkpoints_are_clear_errors() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        let a = model(4);
        let n = norms();
        write_checkpoint(
            &dir,
            &CheckpointData {
                model: &a,
                ema: None,
                normalizers: &n,
                config: "",
                trainer: None,
            },
        )
        .unwrap();
        // another config: hidden 5 instead of 4
        let mut other = model(5);
        let e = load_weights(&dir, &mut other, Weights::Model)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`a.bias`") && e.contains("[5]") && e.contains("[4]"),
            "{e}"
        );
        // another model: a variable the checkpoint lacks
        let mut bigger = model(4);
        let _ = bigger.root().zeros("extra", &[1]);
        let e = load_weights(&dir, &mut bigger, Weights::Model)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`extra`") && e.contains("missing"), "{e}");
        // and one the model lacks
        let mut smaller = VarStore::new(Device::Cpu);
        let _ = nn::linear(smaller.root() / "a", 3, 4, Default::default());
        let e = load_weights(&dir, &mut smaller, Weights::Model)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`b.") && e.contains("not a variable"), "{e}");
        // no EMA written
        let e = load_weights(&dir, &mut model(4), Weights::Ema)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ema.safetensors") && e.contains("missing"),
            "{e}"
        );
        // truncated weights
        let p = dir.join(files::MODEL);
        let bytes = fs::read(&p).unwrap();
        fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = load_weights(&dir, &mut model(4), Weights::Model)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.safetensors") && e.contains("corrupt"),
            "{e}"
        );
        // no trainer state
        let e = read_trainer_state(&dir).unwrap_err().to_string();
        assert!(
            e.contains("trainer_state.json") && e.contains("missing"),
            "{e}"
        );
        // normaliser of the wrong size
        let mut bad = n.clone();
        bad.obs = LinearNormalizer::identity(2);
        fs::write(
            dir.join(files::NORMALIZER),
            serde_json::to_string(&bad).unwrap(),
        )
        .unwrap();
        let e = read_normalizers(&dir).unwrap_err().to_string();
        assert!(
            e.contains("obs normaliser") && e.contains("3 dimensions"),
            "{e}"
        );
    }

    /// Forged safetensors headers are errors (safetensors validates the header
    /// length, ≤ 100 MB and inside the file, and that the tensors end at EOF);
    /// nothing is allocated from what the header declares.
    #[test]
    fn forged_safetensors_headers_are_errors() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("forged.safetensors");
        let with_header = |len: u64, json: &str| {
            let mut b = len.to_le_bytes().to_vec();
            b.extend_from_slice(json.as_bytes());
            b.extend_from_slice(&[0u8; 16]);
            b
        };
        let huge_tensor =
            r#"{"w":{"dtype":"F32","shape":[1099511627776],"data_offsets":[0,4398046511104]}}"#;
        let past_eof = r#"{"w":{"dtype":"F32","shape":[8],"data_offsets":[0,32]}}"#;
        for bytes in [
            with_header(u64::MAX, "{}"),
            with_header(1 << 40, "{}"),
            with_header(huge_tensor.len() as u64, huge_tensor),
            with_header(past_eof.len() as u64, past_eof),
        ] {
            fs::write(&p, &bytes).unwrap();
            let e = read_tensors(&p).unwrap_err().to_string();
            assert!(
                e.contains("forged.safetensors") && e.contains("corrupt"),
                "{e}"
            );
        }
    }
}
