//! `vadf import`: Diffusion Policy and LeRobot diffusion checkpoints into vadf
//! checkpoint directories (see [`vadf_runtime::checkpoint`]).
//!
//! - [`import_dp`]: a DP policy `state_dict` exported to safetensors (by
//!   `tools/export_dp_ckpt.py`): `model.*` is the `ConditionalUnet1D` (DP's
//!   names are the `dp-unet` backbone's), `normalizer.params_dict.<key>.{scale,offset}`
//!   are DP's `LinearNormalizer` parameters (`<key>` = `obs` and `action` for
//!   the low-dim policies).
//! - [`import_lerobot`]: a LeRobot diffusion checkpoint directory
//!   (`config.json` + `model.safetensors`): `diffusion.unet.*` renamed to DP's
//!   names by [`vadf_dp_unet::names::lerobot_to_dp_name`], normalisers from LeRobot's
//!   `Normalize` buffers (`normalize_inputs.buffer_observation_state.{min,max}`
//!   or `{mean,std}`, `unnormalize_outputs.buffer_action.*`), and the network
//!   and scheduler options of `config.json` checked against the given config.
//!
//! Which tensors are the network's, under which name, is the backbone's
//! knowledge ([`vadf_dp_unet::names`]). Both build the config's backbone, load
//! them with the strict loader (an error names every missing, unexpected or
//! mis-shaped tensor, in the source's own naming, with both shapes), and
//! write `model.safetensors` and `ema.safetensors` (the same weights: DP's
//! exported EMA policy, LeRobot's only weights), `normalizer.json` and
//! `config.toml` (the given config's text).
use std::collections::HashMap;
use std::path::Path;

use std::path::PathBuf;

use tch::Tensor;
use vadf_api::{Result, VadfError};
use vadf_runtime::checkpoint::{self, CheckpointData, Normalizers};
use vadf_runtime::data::LinearNormalizer;
use vadf_runtime::Composition;
use vadf_dp_unet::names::{dp_normalizer_name, lerobot_buffer_name, Format, NameMap};

/// `vadf import` sources.
#[derive(clap::Subcommand)]
pub enum Command {
    /// A Diffusion Policy policy state_dict in safetensors (tools/export_dp_ckpt.py writes one).
    Dp {
        /// safetensors with `model.*` and `normalizer.params_dict.*`.
        #[arg(long)]
        state_dict: PathBuf,
        /// The vadf config the policy matches ([policy], [backbone] dp-unet, [noise]).
        #[arg(long)]
        config: PathBuf,
        /// Checkpoint directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Normaliser key of the low-dim observation.
        #[arg(long, default_value = "obs")]
        obs_key: String,
    },
    /// A LeRobot diffusion checkpoint directory (config.json + model.safetensors).
    Lerobot {
        /// The LeRobot checkpoint directory.
        #[arg(long)]
        dir: PathBuf,
        /// The vadf config the policy matches.
        #[arg(long)]
        config: PathBuf,
        /// Checkpoint directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Write identity normalisers when the checkpoint has no normaliser buffers.
        #[arg(long)]
        identity_normalizer: bool,
    },
}

/// Runs the import and prints what it wrote.
pub fn run(c: Command) -> Result<()> {
    let (r, out) = match c {
        Command::Dp {
            state_dict,
            config,
            out,
            obs_key,
        } => (import_dp(&state_dict, &config, &out, &obs_key)?, out),
        Command::Lerobot {
            dir,
            config,
            out,
            identity_normalizer,
        } => (
            import_lerobot(&dir, &config, &out, identity_normalizer)?,
            out,
        ),
    };
    println!(
        "{}: {} tensors, {} parameters; normalisers from {}; {} source tensors unused",
        out.display(),
        r.tensors,
        super::inspect::thousands(r.parameters),
        r.normalizer_source,
        r.unused.len()
    );
    Ok(())
}

/// What an import did.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportReport {
    /// Backbone variables written.
    pub tensors: usize,
    /// Scalar parameters written.
    pub parameters: i64,
    /// Source tensors not used (sorted; e.g. DP's `normalizer.*.input_stats.*`).
    pub unused: Vec<String>,
    /// Where the normalisers came from.
    pub normalizer_source: String,
}

fn tensor_map(tensors: &[(String, Tensor)]) -> HashMap<&str, &Tensor> {
    tensors.iter().map(|(n, t)| (n.as_str(), t)).collect()
}

fn to_vec(name: &str, t: &Tensor, dim: usize, file: &str) -> Result<Vec<f32>> {
    if t.size() != [dim as i64] {
        return Err(VadfError::shape(
            format!("{file}: `{name}`"),
            format!("[{dim}] (the config's dimension)"),
            format!("{:?}", t.size()),
        ));
    }
    Vec::<f32>::try_from(t.to_kind(tch::Kind::Float))
        .map_err(|e| VadfError::invalid(format!("{file}: `{name}`"), format!("unreadable: {e}")))
}

/// Builds the config's backbone, copies `model` (DP names) into it with every
/// variable required, and writes the checkpoint. `source_name` maps a DP name
/// to the name the source file uses (for error messages).
fn write_import(
    comp: &Composition,
    config_text: &str,
    model: &[(String, Tensor)],
    source_name: &dyn Fn(&str) -> String,
    file: &str,
    normalizers: Normalizers,
    out: &Path,
) -> Result<(usize, i64)> {
    let table = comp.require("backbone", "`vadf import`")?;
    let ctx = comp.context("backbone")?;
    let mut denoiser = comp.registry.build_denoiser(&ctx, table)?;
    checkpoint::load_strict(denoiser.var_store_mut(), model, file, source_name)?;
    let ema: Vec<(String, Tensor)> = {
        let mut v: Vec<(String, Tensor)> = denoiser.var_store().variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let parameters: i64 = ema.iter().map(|(_, t)| t.numel() as i64).sum();
    let tensors = ema.len();
    checkpoint::write_checkpoint(
        out,
        &CheckpointData {
            model: denoiser.var_store(),
            ema: Some(ema),
            normalizers: &normalizers,
            config: config_text,
            trainer: None,
        },
    )?;
    Ok((tensors, parameters))
}

/// The network's tensors of `all` under their dp-unet names, and the name map.
fn network(
    format: Format,
    all: &[(String, Tensor)],
    file: &str,
) -> Result<(Vec<(String, Tensor)>, NameMap)> {
    let names = NameMap::new(format, all.iter().map(|(n, _)| n.as_str()))
        .map_err(|e| VadfError::invalid(file, e.to_string()))?;
    let map = tensor_map(all);
    let model = names
        .weights
        .iter()
        .map(|(src, dp)| (dp.clone(), map[src.as_str()].shallow_clone()))
        .collect();
    Ok((model, names))
}

fn load_config(config: &Path) -> Result<(Composition, String)> {
    let text = std::fs::read_to_string(config).map_err(|e| VadfError::io(config, e))?;
    let comp = Composition::from_str(config, &text)?;
    Ok((comp, text))
}

/// Imports a Diffusion Policy policy `state_dict` (safetensors) into `out`.
///
/// `obs_key` is the normaliser key of the low-dim observation (`obs` for
/// DP's low-dim policies, e.g. `agent_pos` for its image policies).
pub fn import_dp(
    state_dict: &Path,
    config: &Path,
    out: &Path,
    obs_key: &str,
) -> Result<ImportReport> {
    let (comp, text) = load_config(config)?;
    let file = state_dict.display().to_string();
    let all = checkpoint::read_tensors(state_dict)?;
    let (model, names) = network(Format::DpPolicy, &all, &file)?;
    let p = &comp.config.policy;
    let map = tensor_map(&all);
    let norm = |key: &str, dim: usize| -> Result<LinearNormalizer> {
        let get = |what: &str| -> Result<Vec<f32>> {
            let name = dp_normalizer_name(key, what);
            let t = map.get(name.as_str()).ok_or_else(|| {
                VadfError::invalid(
                    &file,
                    format!(
                        "tensor `{name}` (shape [{dim}]) is missing: DP's LinearNormalizer \
                         parameters are needed{}",
                        if key == obs_key {
                            " (another observation key? pass --obs-key)"
                        } else {
                            ""
                        }
                    ),
                )
            })?;
            to_vec(&name, t, dim, &file)
        };
        Ok(LinearNormalizer {
            scale: get("scale")?,
            offset: get("offset")?,
        })
    };
    let normalizers = Normalizers {
        obs: norm(obs_key, p.state_dim)?,
        action: norm("action", p.action_dim)?,
        dims: p.clone(),
    };
    let used_norm: Vec<String> = ["scale", "offset"]
        .iter()
        .flat_map(|w| {
            [
                dp_normalizer_name(obs_key, w),
                dp_normalizer_name("action", w),
            ]
        })
        .collect();
    let (tensors, parameters) = write_import(
        &comp,
        &text,
        &model,
        &|n| names.source_name(n),
        &file,
        normalizers,
        out,
    )?;
    let mut unused: Vec<String> = names
        .other
        .into_iter()
        .filter(|n| !used_norm.contains(n))
        .collect();
    unused.sort();
    Ok(ImportReport {
        tensors,
        parameters,
        unused,
        normalizer_source: format!("normalizer.params_dict.{{{obs_key},action}}.{{scale,offset}}"),
    })
}

/// A LeRobot `Normalize` buffer as a [`LinearNormalizer`]: MIN_MAX
/// (`(x - min) / (max - min + 1e-8) * 2 - 1`) or MEAN_STD
/// (`(x - mean) / (std + 1e-8)`), whichever the buffer holds.
fn lerobot_norm(
    map: &HashMap<&str, &Tensor>,
    base: &str,
    dim: usize,
    file: &str,
) -> Result<Option<LinearNormalizer>> {
    let get = |w: &str| map.get(format!("{base}.{w}").as_str()).copied();
    let v = |w: &str, t: &Tensor| to_vec(&format!("{base}.{w}"), t, dim, file);
    if let (Some(lo), Some(hi)) = (get("min"), get("max")) {
        let (lo, hi) = (v("min", lo)?, v("max", hi)?);
        let scale: Vec<f32> = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| 2.0 / (h - l + 1e-8))
            .collect();
        let offset = lo.iter().zip(&scale).map(|(l, s)| -s * l - 1.0).collect();
        return Ok(Some(LinearNormalizer { scale, offset }));
    }
    if let (Some(mean), Some(std)) = (get("mean"), get("std")) {
        let (mean, std) = (v("mean", mean)?, v("std", std)?);
        let scale: Vec<f32> = std.iter().map(|s| 1.0 / (s + 1e-8)).collect();
        let offset = mean.iter().zip(&scale).map(|(m, s)| -m * s).collect();
        return Ok(Some(LinearNormalizer { scale, offset }));
    }
    Ok(None)
}

fn concat(parts: Vec<LinearNormalizer>) -> LinearNormalizer {
    LinearNormalizer {
        scale: parts.iter().flat_map(|p| p.scale.clone()).collect(),
        offset: parts.iter().flat_map(|p| p.offset.clone()).collect(),
    }
}

/// The config's value of a key (or the plugin default) against `config.json`'s.
fn check_same(
    what: &str,
    ours: serde_json::Value,
    lerobot: Option<&serde_json::Value>,
    errors: &mut Vec<String>,
) {
    if let Some(theirs) = lerobot {
        let same = match (ours.as_f64(), theirs.as_f64()) {
            (Some(a), Some(b)) => (a - b).abs() <= 1e-12 * a.abs().max(1.0),
            _ => &ours == theirs,
        };
        if !same {
            errors.push(format!("{what}: config {ours}, config.json {theirs}"));
        }
    }
}

/// A component table as JSON with its `kind` removed (for the plugin's config struct).
fn params_json(table: Option<&vadf_api::toml::Table>) -> serde_json::Value {
    let mut t = table.cloned().unwrap_or_default();
    t.remove("kind");
    serde_json::to_value(t).unwrap_or(serde_json::Value::Null)
}

/// Imports a LeRobot diffusion checkpoint directory into `out`.
///
/// Only state-based LeRobot policies fit the `dp-unet` backbone: image
/// encoders (`diffusion.rgb_encoder.*`) are refused. An
/// `observation.environment_state` feature is concatenated after
/// `observation.state` per step, as LeRobot's global conditioning does, so the
/// config's `state_dim` must be their sum. Without normaliser buffers (newer
/// LeRobot keeps them in processor files) the import fails unless
/// `identity_if_missing`, which writes identity normalisers.
pub fn import_lerobot(
    dir: &Path,
    config: &Path,
    out: &Path,
    identity_if_missing: bool,
) -> Result<ImportReport> {
    let (comp, text) = load_config(config)?;
    let weights = dir.join("model.safetensors");
    let file = weights.display().to_string();
    let cfg_path = dir.join("config.json");
    let lr_cfg: serde_json::Value = {
        let s = std::fs::read_to_string(&cfg_path).map_err(|e| VadfError::io(&cfg_path, e))?;
        serde_json::from_str(&s).map_err(|e| {
            VadfError::invalid(cfg_path.display().to_string(), format!("not JSON: {e}"))
        })?
    };
    let all = checkpoint::read_tensors(&weights)?;
    let (model, names) = network(Format::LeRobot, &all, &file)?;

    // config.json against the config
    let p = &comp.config.policy;
    let mut errors = Vec::new();
    let bb: vadf_dp_unet::DpUnetConfig =
        serde_json::from_value(params_json(comp.config.backbone.as_ref()))
            .map_err(|e| VadfError::invalid("[backbone]", format!("not a dp-unet table: {e}")))?;
    check_same(
        "horizon",
        p.horizon.into(),
        lr_cfg.get("horizon"),
        &mut errors,
    );
    check_same(
        "n_obs_steps",
        p.n_obs_steps.into(),
        lr_cfg.get("n_obs_steps"),
        &mut errors,
    );
    check_same(
        "[backbone] down_dims",
        serde_json::to_value(&bb.down_dims).unwrap_or_default(),
        lr_cfg.get("down_dims"),
        &mut errors,
    );
    for (ours, theirs, v) in [
        ("kernel_size", "kernel_size", bb.kernel_size as i64),
        ("n_groups", "n_groups", bb.n_groups as i64),
        (
            "diffusion_step_embed_dim",
            "diffusion_step_embed_dim",
            bb.diffusion_step_embed_dim as i64,
        ),
    ] {
        check_same(
            &format!("[backbone] {ours}"),
            v.into(),
            lr_cfg.get(theirs),
            &mut errors,
        );
    }
    check_same(
        "[backbone] cond_predict_scale (LeRobot use_film_scale_modulation)",
        bb.cond_predict_scale.into(),
        lr_cfg.get("use_film_scale_modulation"),
        &mut errors,
    );
    let noise = params_json(comp.config.noise.as_ref());
    let noise_kind = comp
        .config
        .noise
        .as_ref()
        .and_then(|t| t.get("kind"))
        .and_then(|k| k.as_str())
        .unwrap_or("")
        .to_string();
    if let Some(t) = lr_cfg.get("noise_scheduler_type").and_then(|v| v.as_str()) {
        if !noise_kind.is_empty() && !t.eq_ignore_ascii_case(&noise_kind) {
            errors.push(format!(
                "[noise] kind: config \"{noise_kind}\", config.json noise_scheduler_type \"{t}\" \
                 (allowed, but then sampling differs from LeRobot's)"
            ));
        }
    }
    let noise_defaults =
        serde_json::to_value(vadf_noise::DdpmConfig::default()).unwrap_or_default();
    for key in [
        "num_train_timesteps",
        "beta_schedule",
        "beta_start",
        "beta_end",
        "prediction_type",
        "clip_sample",
        "clip_sample_range",
    ] {
        let ours = noise
            .get(key)
            .or_else(|| noise_defaults.get(key))
            .cloned()
            .unwrap_or_default();
        check_same(
            &format!("[noise] {key}"),
            ours,
            lr_cfg.get(key),
            &mut errors,
        );
    }
    if !errors.is_empty() {
        return Err(VadfError::invalid(
            cfg_path.display().to_string(),
            format!(
                "the LeRobot policy was trained with other settings than {} gives; make them \
                 equal: {}",
                config.display(),
                errors.join("; ")
            ),
        ));
    }

    // normalisers
    let map = tensor_map(&all);
    let state_dim_of = |feature: &str| -> Option<usize> {
        for key in ["input_features", "input_shapes"] {
            if let Some(f) = lr_cfg.get(key).and_then(|v| v.get(feature)) {
                let shape = f.get("shape").unwrap_or(f);
                return shape.get(0).and_then(|d| d.as_u64()).map(|d| d as usize);
            }
        }
        None
    };
    let env = "observation.environment_state";
    let env_dim = state_dim_of(env)
        .or_else(|| {
            map.get(format!("{}.min", lerobot_buffer_name("normalize_inputs", env)).as_str())
                .map(|t| t.numel())
        })
        .or_else(|| {
            map.get(format!("{}.mean", lerobot_buffer_name("normalize_inputs", env)).as_str())
                .map(|t| t.numel())
        });
    let state_dim = state_dim_of("observation.state").unwrap_or(p.state_dim - env_dim.unwrap_or(0));
    if state_dim + env_dim.unwrap_or(0) != p.state_dim {
        return Err(VadfError::shape(
            format!("{}: observation features", cfg_path.display()),
            format!("state_dim = {} (the config's [policy])", p.state_dim),
            format!(
                "observation.state {state_dim}{}",
                env_dim
                    .map(|d| format!(" + observation.environment_state {d}"))
                    .unwrap_or_default()
            ),
        ));
    }
    let mut missing = Vec::new();
    let mut obs_parts = Vec::new();
    for (feature, dim) in [("observation.state", Some(state_dim)), (env, env_dim)] {
        let Some(dim) = dim else { continue };
        let base = lerobot_buffer_name("normalize_inputs", feature);
        match lerobot_norm(&map, &base, dim, &file)? {
            Some(n) => obs_parts.push(n),
            None => {
                missing.push(format!("{base}.{{min,max}} or .{{mean,std}}"));
                obs_parts.push(LinearNormalizer::identity(dim));
            }
        }
    }
    let action = match lerobot_norm(
        &map,
        &lerobot_buffer_name("unnormalize_outputs", "action"),
        p.action_dim,
        &file,
    )? {
        Some(n) => n,
        None => match lerobot_norm(
            &map,
            &lerobot_buffer_name("normalize_targets", "action"),
            p.action_dim,
            &file,
        )? {
            Some(n) => n,
            None => {
                missing.push("unnormalize_outputs.buffer_action.{min,max} or .{mean,std}".into());
                LinearNormalizer::identity(p.action_dim)
            }
        },
    };
    if !missing.is_empty() && !identity_if_missing {
        return Err(VadfError::invalid(
            &file,
            format!(
                "normaliser buffers missing: {} (newer LeRobot versions keep them outside \
                 model.safetensors); pass --identity-normalizer to import with identity \
                 normalisers, and normalise observations / actions yourself",
                missing.join(", ")
            ),
        ));
    }
    let normalizer_source = if missing.is_empty() {
        "LeRobot Normalize buffers".to_string()
    } else {
        format!("identity (missing: {})", missing.join(", "))
    };
    let normalizers = Normalizers {
        obs: concat(obs_parts),
        action,
        dims: p.clone(),
    };
    let (tensors, parameters) = write_import(
        &comp,
        &text,
        &model,
        &|n| names.source_name(n),
        &file,
        normalizers,
        out,
    )?;
    let mut unused = names.other;
    unused.sort();
    Ok(ImportReport {
        tensors,
        parameters,
        unused,
        normalizer_source,
    })
}
