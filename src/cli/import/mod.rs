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
//! - Image policies (DP's `obs_encoder.*`, LeRobot's `diffusion.rgb_encoder.*`)
//!   load into the config's `[backbone.image_encoder]` ([`images`]).
//!
//! Which tensors are the network's, under which name, is the backbone's
//! knowledge ([`vadf_dp_unet::names`]). Both build the config's backbone, load
//! them with the strict loader (an error names every missing, unexpected or
//! mis-shaped tensor, in the source's own naming, with both shapes), and
//! write `model.safetensors` and `ema.safetensors` (the same weights: DP's
//! exported EMA policy, LeRobot's only weights), `normalizer.json` and
//! `config.toml` (the given config's text).
mod hydra;
mod images;

use std::collections::HashMap;
use std::path::Path;

use std::path::PathBuf;

use tch::Tensor;
use vadf_api::{PolicyDims, Result, VadfError};
use vadf_dp_unet::names::{dp_normalizer_name, lerobot_buffer_name, Format, NameMap};
use vadf_runtime::checkpoint::{self, CheckpointData, Normalizers};
use vadf_runtime::data::LinearNormalizer;
use vadf_runtime::Composition;

/// `vadf import` sources.
#[derive(clap::Subcommand)]
pub enum Command {
    /// A Diffusion Policy checkpoint: a workspace `.ckpt` as DP writes it
    /// (`--ckpt`), or a policy state_dict in safetensors (`--state-dict`).
    Dp {
        /// safetensors with `model.*` and `normalizer.params_dict.*` (tools/export_dp_ckpt.py writes one).
        #[arg(long, required_unless_present = "ckpt", conflicts_with = "ckpt")]
        state_dict: Option<PathBuf>,
        /// A DP workspace checkpoint (`latest.ckpt`): its EMA policy is read
        /// with a restricted unpickler (tools/export_dp_ckpt.py, run with the
        /// project's Python) and, without --config, its hydra config becomes
        /// a vadf config written as OUT.toml beside the output.
        #[arg(long)]
        ckpt: Option<PathBuf>,
        /// The vadf config the policy matches ([policy], [backbone] dp-unet, [noise]);
        /// with --ckpt, instead of the checkpoint's own config.
        #[arg(long, required_unless_present = "ckpt")]
        config: Option<PathBuf>,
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
    let (r, out) =
        match c {
            Command::Dp {
                state_dict: Some(state_dict),
                config: Some(config),
                out,
                obs_key,
                ..
            } => (import_dp(&state_dict, &config, &out, &obs_key)?, out),
            Command::Dp {
                ckpt: Some(ckpt),
                config,
                out,
                obs_key,
                ..
            } => (
                import_dp_ckpt(&ckpt, config.as_deref(), &out, &obs_key)?,
                out,
            ),
            Command::Dp { .. } => return Err(VadfError::invalid(
                "vadf import dp",
                "give --ckpt FILE.ckpt, or --state-dict FILE.safetensors with --config CONFIG.toml",
            )),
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

/// The vadf config an import is for: composed, and its text (written as `config.toml`).
struct ImportConfig {
    comp: Composition,
    text: String,
}

/// A source file's tensors: all of them, the network's under dp-unet names,
/// and the name map between the two namings.
struct Network {
    /// The file, as messages name it.
    file: String,
    all: Vec<(String, Tensor)>,
    model: Vec<(String, Tensor)>,
    names: NameMap,
}

/// A source file's tensors by name, with the file's name for messages.
struct Lookup<'a> {
    map: HashMap<&'a str, &'a Tensor>,
    file: &'a str,
}

impl Network {
    /// The tensors of the file by name.
    fn lookup(&self) -> Lookup<'_> {
        Lookup {
            map: tensor_map(&self.all),
            file: &self.file,
        }
    }
}

/// The normalisers an import writes, where they came from (for the report),
/// and the source tensors they were read from (not reported as unused).
struct Normalisation {
    normalizers: Normalizers,
    source: String,
    used: Vec<String>,
}

/// Builds the config's backbone, copies the network (DP names) into it with
/// every variable required, and writes the checkpoint. Errors name tensors
/// the way the source file does.
fn write_import(
    cfg: &ImportConfig,
    net: &Network,
    normalizers: Normalizers,
    out: &Path,
) -> Result<(usize, i64)> {
    let mut denoiser = super::inspect::build_backbone(&cfg.comp, "`vadf import`")?;
    checkpoint::load_strict(denoiser.var_store_mut(), &net.model, &net.file, &|n| {
        net.names.source_name(n)
    })?;
    let ema = super::inspect::sorted_variables(denoiser.as_ref());
    let parameters: i64 = ema.iter().map(|(_, t)| t.numel() as i64).sum();
    let tensors = ema.len();
    checkpoint::write_checkpoint(
        out,
        &CheckpointData {
            model: denoiser.var_store(),
            ema: Some(ema),
            normalizers: &normalizers,
            config: &cfg.text,
            trainer: None,
        },
    )?;
    Ok((tensors, parameters))
}

/// Writes the checkpoint ([`write_import`]) and reports it: unused are the
/// source's non-network tensors the normalisers did not use, sorted.
fn finish_import(
    cfg: &ImportConfig,
    net: Network,
    norm: Normalisation,
    out: &Path,
) -> Result<ImportReport> {
    let image_used = images::check(&cfg.comp, &net)?;
    let (tensors, parameters) = write_import(cfg, &net, norm.normalizers, out)?;
    let mut unused: Vec<String> = net
        .names
        .other
        .into_iter()
        .filter(|n| !norm.used.contains(n) && !image_used.contains(n))
        .collect();
    unused.sort();
    Ok(ImportReport {
        tensors,
        parameters,
        unused,
        normalizer_source: norm.source,
    })
}

/// The network's tensors of `all` under the backbone's names, and the name
/// map: a DP-T (`dp-transformer`) keeps DP's names whole, the U-Net
/// backbones take them as `format` spells them.
fn network(
    format: Format,
    backbone: &str,
    all: &[(String, Tensor)],
    file: &str,
) -> Result<(Vec<(String, Tensor)>, NameMap)> {
    let names = all.iter().map(|(n, _)| n.as_str());
    let names = match (format, backbone) {
        (Format::DpPolicy, "dp-transformer") => {
            NameMap::whole(names, vadf_dp_transformer::is_weight_name)
        }
        _ => NameMap::new(format, names),
    }
    .map_err(|e| VadfError::invalid(file, e.to_string()))?;
    let map = tensor_map(all);
    let model = names
        .weights
        .iter()
        .map(|(src, dp)| (dp.clone(), map[src.as_str()].shallow_clone()))
        .collect();
    Ok((model, names))
}

/// Reads a source file's tensors and picks the network's out of them ([`network`]).
fn read_network(path: &Path, format: Format, comp: &Composition) -> Result<Network> {
    let file = path.display().to_string();
    let all = checkpoint::read_tensors(path)?;
    let backbone = comp
        .context("backbone")?
        .kind_of(comp.require("backbone", "`vadf import`")?)?;
    let (model, names) = network(format, &backbone, &all, &file)?;
    Ok(Network {
        file,
        all,
        model,
        names,
    })
}

/// Reads and composes the vadf config.
fn load_config(config: &Path) -> Result<ImportConfig> {
    let text = std::fs::read_to_string(config).map_err(|e| VadfError::io(config, e))?;
    let comp = Composition::from_str(config, &text)?;
    Ok(ImportConfig { comp, text })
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
    let cfg = load_config(config)?;
    let net = read_network(state_dict, Format::DpPolicy, &cfg.comp)?;
    let norm = dp_normalisation(&net, &cfg.comp.config.policy, obs_key)?;
    finish_import(&cfg, net, norm, out)
}

/// The exporter `import_dp_ckpt` runs (tools/export_dp_ckpt.py, built in).
const EXPORT_DP_CKPT: &str = include_str!("../../../tools/export_dp_ckpt.py");

/// Imports a Diffusion Policy workspace checkpoint (`.ckpt`): the exporter
/// writes its EMA policy state_dict and its hydra config (a temporary folder);
/// without `config`, the hydra config becomes `OUT.toml` ([`hydra::vadf_config`]),
/// then [`import_dp`] imports the state_dict against it.
pub fn import_dp_ckpt(
    ckpt: &Path,
    config: Option<&Path>,
    out: &Path,
    obs_key: &str,
) -> Result<ImportReport> {
    if !ckpt.is_file() {
        return Err(VadfError::invalid(
            "--ckpt",
            format!("{}: no such file", ckpt.display()),
        ));
    }
    let tmp = tempfile::tempdir().map_err(|e| VadfError::io(std::env::temp_dir(), e))?;
    let script = tmp.path().join("export_dp_ckpt.py");
    std::fs::write(&script, EXPORT_DP_CKPT).map_err(|e| VadfError::io(&script, e))?;
    let (sd, cfg) = (
        tmp.path().join("policy.safetensors"),
        tmp.path().join("cfg.json"),
    );
    let python = super::venv_python();
    let run = std::process::Command::new(&python)
        .arg(&script)
        .arg(ckpt)
        .arg(&sd)
        .arg("--cfg-json")
        .arg(&cfg)
        .output()
        .map_err(|e| {
            VadfError::invalid(
                "--ckpt",
                format!("cannot run {} (the project's Python with torch: $VADF_VENV, else $VIRTUAL_ENV, which scripts/env.sh sets): {e}", python.display()),
            )
        })?;
    if !run.status.success() {
        return Err(VadfError::invalid(
            "--ckpt",
            format!(
                "{}: {}",
                ckpt.display(),
                String::from_utf8_lossy(&run.stderr).trim()
            ),
        ));
    }
    let config = match config {
        Some(c) => c.to_path_buf(),
        None => {
            let text = std::fs::read_to_string(&cfg).map_err(|e| VadfError::io(&cfg, e))?;
            let json: serde_json::Value = serde_json::from_str(&text)
                .map_err(|e| VadfError::invalid("checkpoint cfg", e.to_string()))?;
            let name = out
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "imported".into());
            let toml_path = out.with_file_name(format!("{name}.toml"));
            let toml = hydra::vadf_config(&json, &name)?;
            vadf_api::atomic::write_atomic(&toml_path, toml.as_bytes())?;
            println!(
                "{}: the checkpoint's hydra config as a vadf config",
                toml_path.display()
            );
            toml_path
        }
    };
    import_dp(&sd, &config, out, obs_key)
}

/// DP's `LinearNormalizer` of `key`: `normalizer.params_dict.<key>.{scale,offset}`,
/// `[dim]` each (`obs_key` is the observation's key, for the hint of a missing one).
fn dp_normalizer(l: &Lookup, key: &str, dim: usize, obs_key: &str) -> Result<LinearNormalizer> {
    let get = |what: &str| -> Result<Vec<f32>> {
        let name = dp_normalizer_name(key, what);
        let t = l.map.get(name.as_str()).ok_or_else(|| {
            VadfError::invalid(
                l.file,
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
        to_vec(&name, t, dim, l.file)
    };
    Ok(LinearNormalizer {
        scale: get("scale")?,
        offset: get("offset")?,
    })
}

/// The normalisers of a DP state_dict: `obs_key`'s and `action`'s
/// `LinearNormalizer` parameters ([`dp_normalizer`]).
fn dp_normalisation(net: &Network, p: &PolicyDims, obs_key: &str) -> Result<Normalisation> {
    let l = net.lookup();
    let normalizers = Normalizers {
        obs: dp_normalizer(&l, obs_key, p.state_dim, obs_key)?,
        action: dp_normalizer(&l, "action", p.action_dim, obs_key)?,
        dims: p.clone(),
    };
    let used = ["scale", "offset"]
        .iter()
        .flat_map(|w| {
            [
                dp_normalizer_name(obs_key, w),
                dp_normalizer_name("action", w),
            ]
        })
        .collect();
    Ok(Normalisation {
        normalizers,
        source: format!("normalizer.params_dict.{{{obs_key},action}}.{{scale,offset}}"),
        used,
    })
}

/// A LeRobot `Normalize` buffer as a [`LinearNormalizer`]: MIN_MAX
/// (`(x - min) / (max - min + 1e-8) * 2 - 1`) or MEAN_STD
/// (`(x - mean) / (std + 1e-8)`), whichever the buffer holds.
fn lerobot_norm(l: &Lookup, base: &str, dim: usize) -> Result<Option<LinearNormalizer>> {
    let get = |w: &str| l.map.get(format!("{base}.{w}").as_str()).copied();
    let v = |w: &str, t: &Tensor| to_vec(&format!("{base}.{w}"), t, dim, l.file);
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

/// The config's `[backbone]` table (its `kind` aside) as a `dp-unet` config.
pub(crate) fn dp_unet_config(comp: &Composition) -> serde_json::Result<vadf_dp_unet::DpUnetConfig> {
    serde_json::from_value(params_json(comp.config.backbone.as_ref()))
}

/// The LeRobot feature concatenated after `observation.state`.
const ENV_STATE: &str = "observation.environment_state";

/// A LeRobot checkpoint's `config.json`.
struct LeRobotConfig {
    path: PathBuf,
    json: serde_json::Value,
}

impl LeRobotConfig {
    /// Reads and parses `path`.
    fn read(path: PathBuf) -> Result<Self> {
        let s = std::fs::read_to_string(&path).map_err(|e| VadfError::io(&path, e))?;
        let json = serde_json::from_str(&s).map_err(|e| {
            VadfError::invalid(path.display().to_string(), format!("not JSON: {e}"))
        })?;
        Ok(LeRobotConfig { path, json })
    }

    /// A top-level key's value.
    fn get(&self, key: &str) -> Option<&serde_json::Value> {
        self.json.get(key)
    }

    /// The first dimension of an input feature's shape (`input_features`, or
    /// older LeRobot's `input_shapes`).
    fn feature_dim(&self, feature: &str) -> Option<usize> {
        for key in ["input_features", "input_shapes"] {
            if let Some(f) = self.get(key).and_then(|v| v.get(feature)) {
                let shape = f.get("shape").unwrap_or(f);
                return shape.get(0).and_then(|d| d.as_u64()).map(|d| d as usize);
            }
        }
        None
    }
}

/// Imports a LeRobot diffusion checkpoint directory into `out`.
///
/// An image policy's `diffusion.rgb_encoder.*` loads into the config's
/// `lerobot` image encoder, its vision options checked ([`images`]). An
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
    let cfg = load_config(config)?;
    let lr = LeRobotConfig::read(dir.join("config.json"))?;
    let net = read_network(&dir.join("model.safetensors"), Format::LeRobot, &cfg.comp)?;
    check_lerobot_config(&cfg.comp, &lr, config)?;
    let p = &cfg.comp.config.policy;
    let norm = lerobot_normalisation(&net, &lr, p, identity_if_missing)?;
    finish_import(&cfg, net, norm, out)
}

/// `config.json`'s network and scheduler options against the config's
/// (`config` names it): one error lists every difference.
fn check_lerobot_config(comp: &Composition, lr: &LeRobotConfig, config: &Path) -> Result<()> {
    let mut errors = Vec::new();
    network_mismatches(comp, lr, &mut errors)?;
    images::lerobot_mismatches(comp, lr, &mut errors);
    noise_mismatches(comp, lr, &mut errors);
    if !errors.is_empty() {
        return Err(VadfError::invalid(
            lr.path.display().to_string(),
            format!(
                "the LeRobot policy was trained with other settings than {} gives; make them \
                 equal: {}",
                config.display(),
                errors.join("; ")
            ),
        ));
    }
    Ok(())
}

/// Differences of the policy's horizons and the `[backbone]` table from `config.json`.
fn network_mismatches(
    comp: &Composition,
    lr: &LeRobotConfig,
    errors: &mut Vec<String>,
) -> Result<()> {
    let p = &comp.config.policy;
    let bb = dp_unet_config(comp)
        .map_err(|e| VadfError::invalid("[backbone]", format!("not a dp-unet table: {e}")))?;
    check_same("horizon", p.horizon.into(), lr.get("horizon"), errors);
    check_same(
        "n_obs_steps",
        p.n_obs_steps.into(),
        lr.get("n_obs_steps"),
        errors,
    );
    check_same(
        "[backbone] down_dims",
        serde_json::to_value(&bb.down_dims).unwrap_or_default(),
        lr.get("down_dims"),
        errors,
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
            lr.get(theirs),
            errors,
        );
    }
    check_same(
        "[backbone] cond_predict_scale (LeRobot use_film_scale_modulation)",
        bb.cond_predict_scale.into(),
        lr.get("use_film_scale_modulation"),
        errors,
    );
    Ok(())
}

/// Differences of the `[noise]` table (or the DDPM defaults) from `config.json`.
fn noise_mismatches(comp: &Composition, lr: &LeRobotConfig, errors: &mut Vec<String>) {
    let noise = params_json(comp.config.noise.as_ref());
    let noise_kind = comp
        .config
        .noise
        .as_ref()
        .and_then(|t| t.get("kind"))
        .and_then(|k| k.as_str())
        .unwrap_or("")
        .to_string();
    if let Some(t) = lr.get("noise_scheduler_type").and_then(|v| v.as_str()) {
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
        check_same(&format!("[noise] {key}"), ours, lr.get(key), errors);
    }
}

/// The normalisers of a LeRobot checkpoint from its `Normalize` buffers;
/// missing buffers are an error unless `identity_if_missing` (then identity).
fn lerobot_normalisation(
    net: &Network,
    lr: &LeRobotConfig,
    p: &PolicyDims,
    identity_if_missing: bool,
) -> Result<Normalisation> {
    let l = net.lookup();
    let dims = observation_dims(lr, &l, p)?;
    let mut missing = Vec::new();
    let obs = obs_normalizer(&l, dims, &mut missing)?;
    let action = action_normalizer(&l, p.action_dim, &mut missing)?;
    if !missing.is_empty() && !identity_if_missing {
        return Err(VadfError::invalid(
            l.file,
            format!(
                "normaliser buffers missing: {} (newer LeRobot versions keep them outside \
                 model.safetensors); pass --identity-normalizer to import with identity \
                 normalisers, and normalise observations / actions yourself",
                missing.join(", ")
            ),
        ));
    }
    let source = if missing.is_empty() {
        "LeRobot Normalize buffers".to_string()
    } else {
        format!("identity (missing: {})", missing.join(", "))
    };
    Ok(Normalisation {
        normalizers: Normalizers {
            obs,
            action,
            dims: p.clone(),
        },
        source,
        used: Vec::new(),
    })
}

/// The dimensions of `observation.state` and (where present)
/// `observation.environment_state`, from `config.json`'s features or the
/// buffers' sizes; their sum must be the config's `state_dim`.
fn observation_dims(
    lr: &LeRobotConfig,
    l: &Lookup,
    p: &PolicyDims,
) -> Result<(usize, Option<usize>)> {
    let buffer_numel = |w: &str| {
        l.map
            .get(format!("{}.{w}", lerobot_buffer_name("normalize_inputs", ENV_STATE)).as_str())
            .map(|t| t.numel())
    };
    let env_dim = lr
        .feature_dim(ENV_STATE)
        .or_else(|| buffer_numel("min"))
        .or_else(|| buffer_numel("mean"));
    let state_dim = lr
        .feature_dim("observation.state")
        .unwrap_or(p.state_dim - env_dim.unwrap_or(0));
    if state_dim + env_dim.unwrap_or(0) != p.state_dim {
        return Err(VadfError::shape(
            format!("{}: observation features", lr.path.display()),
            format!("state_dim = {} (the config's [policy])", p.state_dim),
            format!(
                "observation.state {state_dim}{}",
                env_dim
                    .map(|d| format!(" + observation.environment_state {d}"))
                    .unwrap_or_default()
            ),
        ));
    }
    Ok((state_dim, env_dim))
}

/// The observation normaliser: each present feature's buffer (identity where
/// it has none, recorded in `missing`), concatenated.
fn obs_normalizer(
    l: &Lookup,
    (state_dim, env_dim): (usize, Option<usize>),
    missing: &mut Vec<String>,
) -> Result<LinearNormalizer> {
    let mut parts = Vec::new();
    for (feature, dim) in [("observation.state", Some(state_dim)), (ENV_STATE, env_dim)] {
        let Some(dim) = dim else { continue };
        let base = lerobot_buffer_name("normalize_inputs", feature);
        match lerobot_norm(l, &base, dim)? {
            Some(n) => parts.push(n),
            None => {
                missing.push(format!("{base}.{{min,max}} or .{{mean,std}}"));
                parts.push(LinearNormalizer::identity(dim));
            }
        }
    }
    Ok(concat(parts))
}

/// The action normaliser: `unnormalize_outputs`' buffer, else
/// `normalize_targets`', else identity (recorded in `missing`).
fn action_normalizer(
    l: &Lookup,
    dim: usize,
    missing: &mut Vec<String>,
) -> Result<LinearNormalizer> {
    for module in ["unnormalize_outputs", "normalize_targets"] {
        if let Some(n) = lerobot_norm(l, &lerobot_buffer_name(module, "action"), dim)? {
            return Ok(n);
        }
    }
    missing.push("unnormalize_outputs.buffer_action.{min,max} or .{mean,std}".into());
    Ok(LinearNormalizer::identity(dim))
}
