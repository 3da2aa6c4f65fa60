//! The `dp3` Denoiser: [`Dp3Encoder`] features of every observation step,
//! flattened, as the global condition of vadf-nn's [`ConditionalUnet1D`].
use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device, Kind, Tensor};
use vadf_api::{BuildContext, Denoiser, ObsBatch, PolicyDims, VadfError};
use vadf_nn::{ConditionalUnet1D, UnetConfig};

use crate::{
    init_torch_default, load_named, prepare_batch, Crop, Dp3Encoder, Dp3Error, EncoderConfig,
    LoadReport,
};

/// The plugin name users write as `kind = "dp3"`.
pub const PLUGIN_NAME: &str = "dp3";

/// The `dp3` plugin's TOML table; defaults are DP3's `dp3.yaml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Dp3Params {
    /// Points per cloud after FPS (default: `policy.n_points`, else 512).
    pub n_points: Option<usize>,
    /// Workspace crop box applied before FPS (none: keep every finite point).
    pub crop: Option<Crop>,
    /// Point-feature width (`encoder_output_dim`, 64).
    pub encoder_output_dim: i64,
    /// State MLP sizes, last is its output (`[64, 64]`).
    pub state_mlp_size: Vec<i64>,
    /// LayerNorm in the point MLP (true).
    pub use_layernorm: bool,
    /// `"layernorm"` (DP3) or `"none"` after the point projection.
    pub final_norm: String,
    /// Timestep embedding width (128).
    pub diffusion_step_embed_dim: i64,
    /// U-Net channels per level (`[512, 1024, 2048]`).
    pub down_dims: Vec<i64>,
    /// U-Net kernel size (5).
    pub kernel_size: i64,
    /// GroupNorm groups (8).
    pub n_groups: i64,
    /// DP3's `condition_type`: `"film"` (scale and bias, DP3's default) or
    /// `"add"` (bias only).
    pub condition_type: String,
    /// Optional safetensors with DP3 policy state_dict names (`obs_encoder.*`,
    /// `model.*`), relative to the config file.
    pub weights: Option<String>,
}

impl Default for Dp3Params {
    fn default() -> Self {
        Dp3Params {
            n_points: None,
            crop: None,
            encoder_output_dim: 64,
            state_mlp_size: vec![64, 64],
            use_layernorm: true,
            final_norm: "layernorm".into(),
            diffusion_step_embed_dim: 128,
            down_dims: vec![512, 1024, 2048],
            kernel_size: 5,
            n_groups: 8,
            condition_type: "film".into(),
            weights: None,
        }
    }
}

/// Everything a [`Dp3`] is built from.
#[derive(Debug, Clone, PartialEq)]
pub struct Dp3Config {
    /// Policy dims (state, action, horizon, obs steps).
    pub policy: PolicyDims,
    /// Points per cloud.
    pub n_points: usize,
    /// Workspace crop.
    pub crop: Option<Crop>,
    /// Observation encoder.
    pub encoder: EncoderConfig,
    /// U-Net (global condition `n_obs_steps * encoder.output_dim()`).
    pub unet: UnetConfig,
}

impl Dp3Params {
    /// The full configuration for `policy`.
    pub fn to_config(&self, policy: &PolicyDims) -> Result<Dp3Config, Dp3Error> {
        let bad = |key: &str, message: String| Dp3Error::Config {
            key: key.into(),
            message,
        };
        let cond_predict_scale = match self.condition_type.as_str() {
            "film" => true,
            "add" => false,
            other => {
                return Err(bad(
                    "condition_type",
                    format!(
                        "`{other}`; valid: \"film\", \"add\" (DP3's cross-attention \
                         variants are not implemented)"
                    ),
                ))
            }
        };
        let final_layernorm = match self.final_norm.as_str() {
            "layernorm" => true,
            "none" => false,
            other => {
                return Err(bad(
                    "final_norm",
                    format!("`{other}`; valid: \"layernorm\", \"none\""),
                ))
            }
        };
        if self.state_mlp_size.is_empty() || self.state_mlp_size.iter().any(|&d| d < 1) {
            return Err(bad(
                "state_mlp_size",
                format!("{:?}; need one or more sizes >= 1", self.state_mlp_size),
            ));
        }
        if self.encoder_output_dim < 1 {
            return Err(bad(
                "encoder_output_dim",
                format!("{}; must be >= 1", self.encoder_output_dim),
            ));
        }
        let n_points = self.n_points.or(policy.n_points).unwrap_or(512);
        if n_points == 0 {
            return Err(bad("n_points", "0; must be >= 1".into()));
        }
        if let Some(c) = &self.crop {
            c.check()?;
        }
        let encoder = EncoderConfig {
            state_dim: policy.state_dim as i64,
            out_channels: self.encoder_output_dim,
            use_layernorm: self.use_layernorm,
            final_layernorm,
            state_mlp_size: self.state_mlp_size.clone(),
        };
        let unet = UnetConfig {
            input_dim: policy.action_dim as i64,
            global_cond_dim: Some(policy.n_obs_steps as i64 * encoder.output_dim()),
            diffusion_step_embed_dim: self.diffusion_step_embed_dim,
            down_dims: self.down_dims.clone(),
            kernel_size: self.kernel_size,
            n_groups: self.n_groups,
            cond_predict_scale,
        };
        unet.validate().map_err(|e| match e {
            vadf_nn::NnError::Config { key, message } => bad(key, message),
            other => bad("unet", other.to_string()),
        })?;
        let m = unet.horizon_multiple() as usize;
        if policy.horizon % m != 0 {
            return Err(bad(
                "down_dims",
                format!(
                    "{} levels need a horizon that is a multiple of {m}; policy.horizon is {}",
                    self.down_dims.len(),
                    policy.horizon
                ),
            ));
        }
        Ok(Dp3Config {
            policy: policy.clone(),
            n_points,
            crop: self.crop,
            encoder,
            unet,
        })
    }
}

/// DP3 as a [`Denoiser`]. Variables: `obs_encoder.*` and `model.*`, DP3's
/// policy `state_dict` names.
///
/// * `encode` needs `obs.points [B, To, N, 3]` and `obs.state [B, To, D]`;
///   clouds with `N != n_points` go through [`crate::prepare_cloud`] (crop, FPS)
///   first. Returns `[B, n_obs_steps * 128]` (features of each step, step-major).
/// * `predict` runs the U-Net with that global condition.
#[derive(Debug)]
pub struct Dp3 {
    vs: VarStore,
    encoder: Dp3Encoder,
    unet: ConditionalUnet1D,
    cfg: Dp3Config,
}

impl Dp3 {
    /// Builds on `device` with PyTorch's default initialisation drawn from `seed`.
    pub fn new(cfg: Dp3Config, device: Device, seed: u64) -> Result<Self, Dp3Error> {
        let vs = VarStore::new(device);
        let encoder = Dp3Encoder::new(vs.root() / "obs_encoder", &cfg.encoder);
        let unet = ConditionalUnet1D::new(&(vs.root() / "model"), &cfg.unet).map_err(|e| {
            Dp3Error::Config {
                key: "unet".into(),
                message: e.to_string(),
            }
        })?;
        init_torch_default(&vs, "", seed);
        Ok(Dp3 {
            vs,
            encoder,
            unet,
            cfg,
        })
    }

    /// Builds from the plugin's table; loads `weights` when given.
    pub fn from_params(ctx: &BuildContext, p: &Dp3Params) -> vadf_api::Result<Self> {
        let cfg = p.to_config(&ctx.policy).map_err(|e| config_error(ctx, e))?;
        let d = Dp3::new(cfg, ctx.device, ctx.seed)?;
        if let Some(w) = &p.weights {
            d.load_safetensors(ctx.resolve_path(w))?;
        }
        Ok(d)
    }

    /// The configuration.
    pub fn config(&self) -> &Dp3Config {
        &self.cfg
    }

    /// Number of scalar parameters.
    pub fn num_parameters(&self) -> i64 {
        self.vs
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum()
    }

    /// Loads DP3-named weights (`obs_encoder.*`, `model.*`).
    pub fn load_state_dict(
        &self,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<LoadReport, Dp3Error> {
        load_named(&self.vs, tensors)
    }

    /// [`Dp3::load_state_dict`] from a safetensors file.
    pub fn load_safetensors(&self, path: impl AsRef<Path>) -> vadf_api::Result<LoadReport> {
        let path = path.as_ref();
        let map: HashMap<String, Tensor> = Tensor::read_safetensors(path)
            .map_err(|e| VadfError::invalid(format!("weights {}", path.display()), e.to_string()))?
            .into_iter()
            .collect();
        Ok(self.load_state_dict(&map)?)
    }

    fn encode_inner(&self, obs: &ObsBatch) -> Result<Tensor, Dp3Error> {
        let c = &self.cfg;
        let (to, d) = (c.policy.n_obs_steps as i64, c.policy.state_dim as i64);
        let points = obs.points.as_ref().ok_or_else(|| Dp3Error::Shape {
            tensor: "obs.points".into(),
            expected: format!("[B, {to}, N, 3] point clouds (dp3 needs them)"),
            found: "none".into(),
        })?;
        let s = obs.state.size();
        let b = s.first().copied().unwrap_or(0);
        if s.len() != 3 || s[1] < to || s[2] != d {
            return Err(Dp3Error::Shape {
                tensor: "obs.state".into(),
                expected: format!("[B, >= {to}, {d}]"),
                found: format!("{s:?}"),
            });
        }
        let ps = points.size();
        if ps.len() != 4 || ps[0] != b || ps[1] < to || ps[3] != 3 {
            return Err(Dp3Error::Shape {
                tensor: "obs.points".into(),
                expected: format!("[{b}, >= {to}, N, 3]"),
                found: format!("{ps:?}"),
            });
        }
        let dev = self.vs.device();
        let pts = prepare_batch(&points.narrow(1, 0, to), c.crop.as_ref(), c.n_points)?
            .to_kind(Kind::Float)
            .to_device(dev);
        let state = obs
            .state
            .narrow(1, 0, to)
            .to_kind(Kind::Float)
            .to_device(dev);
        let n = c.n_points as i64;
        let feat = self
            .encoder
            .forward(&pts.reshape([b * to, n, 3]), &state.reshape([b * to, d]));
        Ok(feat.reshape([b, -1]))
    }
}

impl Denoiser for Dp3 {
    fn var_store(&self) -> &VarStore {
        &self.vs
    }

    fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    fn encode(&self, obs: &ObsBatch, _train: bool) -> vadf_api::Result<Tensor> {
        Ok(self.encode_inner(obs)?)
    }

    fn predict(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        _train: bool,
    ) -> vadf_api::Result<Tensor> {
        let p = &self.cfg.policy;
        let s = sample.size();
        if s.len() != 3 || s[1] != p.horizon as i64 || s[2] != p.action_dim as i64 {
            return Err(VadfError::shape(
                "sample",
                format!(
                    "[B, {}, {}] (batch, horizon, action_dim)",
                    p.horizon, p.action_dim
                ),
                format!("{s:?}"),
            ));
        }
        Ok(self.unet.forward(sample, timesteps, Some(cond))?)
    }
}

fn config_error(ctx: &BuildContext, e: Dp3Error) -> VadfError {
    match e {
        Dp3Error::Config { key, message } => ctx.config_error(&key, message),
        other => other.into(),
    }
}

fn parse_checked(ctx: &BuildContext, table: &vadf_api::toml::Table) -> vadf_api::Result<Dp3Params> {
    let p: Dp3Params = ctx.parse(table)?;
    p.to_config(&ctx.policy).map_err(|e| config_error(ctx, e))?;
    if let Some(w) = &p.weights {
        ctx.existing_file("weights", w)?;
    }
    Ok(p)
}

fn validate(ctx: &BuildContext, table: &vadf_api::toml::Table) -> vadf_api::Result<()> {
    parse_checked(ctx, table).map(|_| ())
}

fn build(ctx: &BuildContext, table: &vadf_api::toml::Table) -> vadf_api::Result<Box<dyn Denoiser>> {
    let p = parse_checked(ctx, table)?;
    Ok(Box::new(Dp3::from_params(ctx, &p)?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: PLUGIN_NAME,
        description: "DP3: point-cloud encoder (crop + FPS) conditioning a ConditionalUnet1D",
        validate,
        build: vadf_api::Constructor::Denoiser(build),
    }
}
