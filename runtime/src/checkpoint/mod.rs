//! Checkpoint directories, written crash-safely and checked when read.
//!
//! ```text
//! <dir>/model.safetensors          the model's variables
//! <dir>/ema.safetensors            EMA weights (when EMA is enabled)
//! <dir>/normalizer.json            obs and action LinearNormalizer + PolicyDims
//! <dir>/config.toml                the resolved run config, as the caller gave it
//! <dir>/trainer_state.json         step, RNG state, optimiser step, EMA step, sampler JSON states
//! <dir>/trainer_state.safetensors  optimiser moments and sampler tensors
//! <dir>/manifest.json              every other file's name, size and SHA-256
//! ```
//!
//! The directory is written next to the target (`.<name>.tmp-<pid>-<n>`),
//! the manifest last, the whole tree fsynced, then committed with
//! [`vadf_api::atomic::commit_dir`] (an existing target moved aside, the new
//! one renamed into place, the old one removed), so a `kill -9` at any
//! instant leaves the old or the new complete checkpoint. Writers and readers
//! first [`vadf_api::atomic::recover`] the directory: a target missing while
//! a dead writer's moved-aside copy exists is put back, dead writers' temps
//! are removed. Every file read is checked against the manifest.
//!
//! Test hook: besides the protocol's points ([`vadf_api::atomic::CRASH_POINTS`]),
//! `VADF_TEST_CRASH_AT=checkpoint-partial` (debug builds) kills the process
//! when the temporary directory holds the model weights only.
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Tensor};
use vadf_api::{atomic, rng::Rng, PolicyDims};

use crate::data::LinearNormalizer;
use crate::error::{Result, RuntimeError};
/// The tensors under `prefix.`, the prefix removed (the trainer state's parts).
pub use vadf_nn::strip_prefix;

pub mod manifest;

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
    /// Names, sizes and SHA-256 of the other files.
    pub const MANIFEST: &str = "manifest.json";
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
    })
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let js = serde_json::to_string_pretty(value)
        .map_err(|e| RuntimeError::invalid(path.display().to_string(), e.to_string()))?;
    fs::write(path, js).map_err(io(path))
}

fn sorted_vars(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Every file of `data` and the manifest into the (new, empty) directory `tmp`.
fn write_files(tmp: &Path, target: &Path, data: &CheckpointData) -> Result<()> {
    write_tensors(&tmp.join(files::MODEL), &sorted_vars(data.model))?;
    atomic::crash_point("checkpoint-partial", target);
    if let Some(ema) = &data.ema {
        write_tensors(&tmp.join(files::EMA), ema)?;
    }
    write_json(&tmp.join(files::NORMALIZER), data.normalizers)?;
    let cfg = tmp.join(files::CONFIG);
    fs::write(&cfg, data.config).map_err(io(&cfg))?;
    if let Some((state, tensors)) = &data.trainer {
        write_json(&tmp.join(files::TRAINER_JSON), state)?;
        write_tensors(&tmp.join(files::TRAINER_TENSORS), tensors)?;
    }
    manifest::write(tmp)?;
    Ok(atomic::sync_tree(tmp)?)
}

/// Writes a checkpoint directory crash-safely (see the module docs).
pub fn write_checkpoint(dir: &Path, data: &CheckpointData) -> Result<()> {
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).map_err(io(parent))?;
    }
    atomic::recover(dir)?;
    let tmp = atomic::temp_sibling(dir)?;
    fs::create_dir(&tmp).map_err(io(&tmp))?;
    if let Err(e) = write_files(&tmp, dir, data) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if let Err(e) = atomic::commit_dir(&tmp, dir) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e.into());
    }
    Ok(())
}

/// Recovers every checkpoint under `dir` (a run's `checkpoints/`) from saves
/// a crash cut short; what was put back or removed is logged.
pub fn recover_all(dir: &Path) -> Result<()> {
    for r in atomic::recover_children(dir)? {
        if let Some(p) = &r.restored {
            tracing::warn!(
                "restored a checkpoint an interrupted save had moved aside: {}",
                p.display()
            );
        }
        for p in &r.removed {
            tracing::info!("removed what an interrupted save left: {}", p.display());
        }
    }
    Ok(())
}

/// The path of `file` in the checkpoint `dir` (recovered first), checked
/// against the manifest; `missing` says why the file could be absent.
fn checked(dir: &Path, file: &str, missing: &str) -> Result<PathBuf> {
    atomic::recover(dir)?;
    let p = dir.join(file);
    if !p.is_file() {
        return Err(RuntimeError::invalid(
            "checkpoint",
            format!("{} is missing; {missing}", p.display()),
        ));
    }
    manifest::verify(dir, file)?;
    Ok(p)
}

fn need(dir: &Path, file: &str) -> Result<PathBuf> {
    let why = format!(
        "{} is not a complete vadf checkpoint directory",
        dir.display()
    );
    checked(dir, file, &why)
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

/// The EMA weights of a checkpoint.
pub fn read_ema(dir: &Path) -> Result<Vec<(String, Tensor)>> {
    let why = "trained without EMA? load the model weights instead";
    read_tensors(&checked(dir, files::EMA, why)?)
}

/// Loads the chosen weights of a checkpoint into `vs` (strict names and shapes).
pub fn load_weights(dir: &Path, vs: &mut VarStore, which: Weights) -> Result<()> {
    let (file, t) = match which {
        Weights::Ema => (dir.join(files::EMA), read_ema(dir)?),
        Weights::Model => {
            let p = need(dir, files::MODEL)?;
            let t = read_tensors(&p)?;
            (p, t)
        }
    };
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
                state_indices: None,
            },
        }
    }

    fn state() -> TrainerState {
        TrainerState {
            step: 7,
            total_steps: 10,
            seed: 1,
            rng: vadf_api::rng::seeded(3),
            optimizer_step: 7,
            ema_step: Some(7),
            timestep_sampler: serde_json::json!({"kind": "uniform"}),
            episode_sampler: serde_json::json!({}),
            n_train_episodes: 3,
        }
    }

    /// Every file a training checkpoint has.
    fn full<'a>(a: &'a VarStore, n: &'a Normalizers) -> CheckpointData<'a> {
        CheckpointData {
            model: a,
            ema: Some(sorted_vars(a)),
            normalizers: n,
            config: "[train]\nsteps = 10\n",
            trainer: Some((
                state(),
                vec![(
                    "optimizer.x".into(),
                    Tensor::ones([2], tch::kind::FLOAT_CPU),
                )],
            )),
        }
    }

    #[test]
    fn round_trip_and_overwrite_atomically() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        let a = model(4);
        let n = norms();
        let state = state();
        let data = full(&a, &n);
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
        manifest::write(&dir).unwrap(); // as if written so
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

    /// Each reader of one file, as `vadf` loads a checkpoint.
    fn read(dir: &Path, file: &str) -> Result<()> {
        match file {
            files::MODEL => load_weights(dir, &mut model(4), Weights::Model),
            files::EMA => load_weights(dir, &mut model(4), Weights::Ema),
            files::NORMALIZER => read_normalizers(dir).map(|_| ()),
            files::CONFIG => read_config(dir).map(|_| ()),
            _ => read_trainer_state(dir).map(|_| ()),
        }
    }

    #[test]
    fn a_flipped_byte_in_any_file_is_refused_naming_it() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        let (a, n) = (model(4), norms());
        write_checkpoint(&dir, &full(&a, &n)).unwrap();
        let m = manifest::read(&dir).unwrap().unwrap();
        let listed: Vec<&str> = m.files.iter().map(|f| f.name.as_str()).collect();
        let all = [
            files::CONFIG,
            files::EMA,
            files::MODEL,
            files::NORMALIZER,
            files::TRAINER_JSON,
            files::TRAINER_TENSORS,
        ];
        assert_eq!(listed, all);
        for file in all {
            read(&dir, file).unwrap();
            let p = dir.join(file);
            let good = fs::read(&p).unwrap();
            let mut bad = good.clone();
            bad[good.len() / 2] ^= 0x01;
            fs::write(&p, &bad).unwrap();
            let e = read(&dir, file).unwrap_err().to_string();
            assert!(
                e.contains(&p.display().to_string())
                    && e.contains("SHA-256")
                    && e.contains("corrupt"),
                "{file}: {e}"
            );
            fs::write(&p, &good).unwrap();
        }
        // a checkpoint of an older vadf (no manifest) still loads
        fs::remove_file(dir.join(files::MANIFEST)).unwrap();
        read(&dir, files::MODEL).unwrap();
    }

    #[test]
    fn loading_puts_back_a_checkpoint_a_killed_save_moved_aside() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("last");
        let (a, n) = (model(4), norms());
        write_checkpoint(&dir, &full(&a, &n)).unwrap();
        // what a save killed between moving `last` aside and renaming the
        // new one in leaves (pid 4194999 cannot exist on Linux: dead)
        fs::rename(&dir, d.path().join(".last.old-4194999-0")).unwrap();
        fs::create_dir(d.path().join(".last.tmp-4194999-1")).unwrap();
        assert_eq!(read_normalizers(&dir).unwrap(), n);
        let left: Vec<_> = fs::read_dir(d.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "only `last` is left");
        // and a save does the same before writing
        fs::rename(&dir, d.path().join(".last.old-4194999-2")).unwrap();
        write_checkpoint(&dir, &full(&a, &n)).unwrap();
        let left: Vec<_> = fs::read_dir(d.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "only `last` is left");
    }
}
