//! # vadf-dp-unet
//!
//! DP-C, Diffusion Policy's `ConditionalUnet1D` backbone, as a
//! [`vadf_api::Denoiser`] registered under the name `dp-unet`. The
//! observation condition is DP's `obs_as_global_cond`: the `n_obs_steps`
//! state rows flattened, `[B, n_obs_steps * state_dim]`, appended to the
//! timestep embedding and fed to every residual block by FiLM. With an
//! `image_encoder` table ([`vadf_vision`]: DP's ResNet-18 or LeRobot's
//! spatial-softmax encoder) each step's camera frame is encoded and its
//! features joined to the step's state, in the reference's order (DP:
//! image then state; LeRobot: state then image), before flattening.
//!
//! Parameter names are DP's `state_dict` names (see `vadf-nn`), so DP
//! weights load with [`DpUnet::load_dp_state_dict`]; [`names`] says which
//! tensors of a DP or LeRobot checkpoint are the network's.
#![warn(missing_docs)]

pub mod names;

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vadf_api::{BuildContext, Denoiser, ObsBatch, PolicyDims, PreparedDenoiser, Result, VadfError};
use vadf_nn::{ConditionalUnet1D, LoadReport, UnetConfig, UnetPlan};
use vadf_vision::{ImageEncoder, ImageEncoderConfig};

/// The crate's errors.
#[derive(Debug, thiserror::Error)]
pub enum DpUnetError {
    /// A configuration value is unusable.
    #[error("invalid dp-unet config `{key}`: {message}")]
    Config {
        /// The parameter.
        key: &'static str,
        /// What was wrong and what is valid.
        message: String,
    },
    /// A checkpoint's tensor is not one this backbone can take.
    #[error("`{name}`: {message}")]
    Tensor {
        /// The tensor, in the checkpoint's naming.
        name: String,
        /// What is wrong with it.
        message: String,
    },
    /// A checkpoint has none of the network's tensors.
    #[error("no {expected} (top-level names: {top_level})")]
    NoNetwork {
        /// Which tensors were looked for.
        expected: String,
        /// The checkpoint's top-level name segments.
        top_level: String,
    },
    /// The shared layers failed.
    #[error(transparent)]
    Nn(#[from] vadf_nn::NnError),
    /// The image encoder failed.
    #[error(transparent)]
    Vision(#[from] vadf_vision::VisionError),
}

impl From<DpUnetError> for VadfError {
    fn from(e: DpUnetError) -> Self {
        match e {
            DpUnetError::Nn(n) => n.into(),
            DpUnetError::Vision(v) => v.into(),
            other => VadfError::plugin("vadf-dp-unet", other),
        }
    }
}

/// The `dp-unet` plugin's TOML table; defaults are DP-C's (Push-T low-dim).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DpUnetConfig {
    /// Width of the timestep embedding.
    pub diffusion_step_embed_dim: i64,
    /// Channels per U-Net level.
    pub down_dims: Vec<i64>,
    /// Convolution kernel size.
    pub kernel_size: i64,
    /// GroupNorm groups.
    pub n_groups: i64,
    /// FiLM with scale and bias (true) or bias only.
    pub cond_predict_scale: bool,
    /// Observations as a global condition (DP's default). `false` (DP's
    /// inpainting variant, observations inside the trajectory) is not supported.
    pub obs_as_global_cond: bool,
    /// The camera frame's encoder (none: state only); needs `policy.image_size`.
    pub image_encoder: Option<ImageEncoderConfig>,
}

impl Default for DpUnetConfig {
    fn default() -> Self {
        DpUnetConfig {
            diffusion_step_embed_dim: 256,
            down_dims: vec![256, 512, 1024],
            kernel_size: 5,
            n_groups: 8,
            cond_predict_scale: true,
            obs_as_global_cond: true,
            image_encoder: None,
        }
    }
}

impl DpUnetConfig {
    /// The network config for `dims` (checked, including the horizon).
    pub fn unet_config(&self, dims: &PolicyDims) -> std::result::Result<UnetConfig, DpUnetError> {
        if !self.obs_as_global_cond {
            return Err(DpUnetError::Config {
                key: "obs_as_global_cond",
                message: "only `true` is supported: observations condition the U-Net globally; \
                          DP's inpainting variant (observations inside the trajectory) is not implemented"
                    .into(),
            });
        }
        if dims.state_dim == 0 || dims.action_dim == 0 || dims.n_obs_steps == 0 {
            return Err(DpUnetError::Config {
                key: "policy",
                message: format!(
                    "state_dim ({}), action_dim ({}) and n_obs_steps ({}) must be at least 1",
                    dims.state_dim, dims.action_dim, dims.n_obs_steps
                ),
            });
        }
        let u = UnetConfig {
            input_dim: dims.action_dim as i64,
            global_cond_dim: Some(dims.n_obs_steps as i64 * self.step_features(dims)?),
            diffusion_step_embed_dim: self.diffusion_step_embed_dim,
            down_dims: self.down_dims.clone(),
            kernel_size: self.kernel_size,
            n_groups: self.n_groups,
            cond_predict_scale: self.cond_predict_scale,
        };
        u.validate()?;
        let m = u.horizon_multiple();
        if dims.horizon == 0 || dims.horizon as i64 % m != 0 {
            return Err(DpUnetError::Config {
                key: "down_dims",
                message: format!(
                    "{} levels need a horizon that is a multiple of {m}; the policy's horizon is {}",
                    self.down_dims.len(),
                    dims.horizon
                ),
            });
        }
        Ok(u)
    }
}

impl DpUnetConfig {
    /// Condition features per observation step: the state, plus the image
    /// features when there is an encoder (checked against `policy.image_size`).
    pub fn step_features(&self, dims: &PolicyDims) -> std::result::Result<i64, DpUnetError> {
        let state = dims.state_dim as i64;
        match (&self.image_encoder, dims.image_size) {
            (None, None) => Ok(state),
            (Some(e), Some([h, w])) => {
                e.validate([h as i64, w as i64])?;
                Ok(state + e.feature_dim())
            }
            (Some(_), None) => Err(DpUnetError::Config {
                key: "image_encoder",
                message: "the policy has no images: set `[policy] image_size = [H, W]` \
                          (and a robot or dataset that provides frames of that size)"
                    .into(),
            }),
            (None, Some(_)) => Err(DpUnetError::Config {
                key: "image_encoder",
                message: "`policy.image_size` is set but the backbone has no image encoder: \
                          add `[backbone.image_encoder]` with `kind = \"dp\"` (Diffusion \
                          Policy's ResNet-18) or `kind = \"lerobot\"` (LeRobot's spatial softmax)"
                    .into(),
            }),
        }
    }
}

/// DP-C: a [`ConditionalUnet1D`] over the action chunk, conditioned on the
/// flattened observation window (and its encoded camera frames).
pub struct DpUnet {
    vs: VarStore,
    net: ConditionalUnet1D,
    image: Option<ImageEncoder>,
    cond_dim: i64,
    dims: PolicyDims,
}

impl DpUnet {
    /// Builds the network on `device`. Initialisation is PyTorch's default,
    /// drawn after `tch::manual_seed(seed)` (this reseeds torch's global RNG).
    /// Seeding and drawing hold a process-wide lock, so two networks built
    /// at once on different threads (parallel tests, eval workers) still get
    /// the initialisation of their own seed.
    pub fn new(
        config: &DpUnetConfig,
        dims: &PolicyDims,
        device: Device,
        seed: u64,
    ) -> std::result::Result<Self, DpUnetError> {
        let ucfg = config.unet_config(dims)?;
        static SEEDED_INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let guard = SEEDED_INIT.lock().unwrap_or_else(|p| p.into_inner());
        tch::manual_seed(seed as i64);
        let vs = VarStore::new(device);
        let net = ConditionalUnet1D::new(&vs.root(), &ucfg)?;
        let image = match (&config.image_encoder, dims.image_size) {
            (Some(e), Some([h, w])) => {
                Some(ImageEncoder::new(&vs.root(), e, [h as i64, w as i64])?)
            }
            _ => None,
        };
        drop(guard);
        Ok(DpUnet {
            vs,
            net,
            image,
            cond_dim: ucfg.global_cond_dim.unwrap_or(0),
            dims: dims.clone(),
        })
    }

    /// The network.
    pub fn network(&self) -> &ConditionalUnet1D {
        &self.net
    }

    /// Loads weights named as DP's `ConditionalUnet1D.state_dict()`, exactly
    /// those (strip a policy checkpoint's `model` prefix first with
    /// `vadf_nn::strip_prefix`).
    pub fn load_dp_state_dict(&mut self, tensors: &[(String, Tensor)]) -> Result<LoadReport> {
        Ok(vadf_nn::load_strict(&self.vs, tensors, |_| false)?)
    }
}

impl Denoiser for DpUnet {
    fn var_store(&self) -> &VarStore {
        &self.vs
    }

    fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    fn encode(&self, obs: &ObsBatch, train: bool) -> Result<Tensor> {
        let s = obs.state.size();
        let (to, ds) = (self.dims.n_obs_steps as i64, self.dims.state_dim as i64);
        if s.len() != 3 || s[1] != to || s[2] != ds || s[0] < 1 {
            return Err(VadfError::shape(
                "obs.state",
                format!("[B, {to}, {ds}] (B >= 1, n_obs_steps, state_dim)"),
                format!("{s:?}"),
            ));
        }
        if obs.state.kind() != Kind::Float {
            return Err(VadfError::shape(
                "obs.state",
                "float32",
                format!("{:?}", obs.state.kind()),
            ));
        }
        let state = obs.state.f_to_device(self.vs.device())?;
        let Some(encoder) = &self.image else {
            // DP: global_cond = nobs[:, :To].reshape(B, -1)
            return Ok(state.f_reshape([s[0], to * ds])?);
        };
        let [h, w] = self.dims.image_size.map_or([0, 0], |s| s.map(i64::from));
        let expected = format!(
            "[{}, {to}, 3, {h}, {w}] float in [0, 1] (policy.image_size)",
            s[0]
        );
        let images = obs
            .image
            .as_ref()
            .ok_or_else(|| VadfError::shape("obs.image", expected.clone(), "none"))?;
        if images.size() != [s[0], to, 3, h, w] || images.kind() != Kind::Float {
            return Err(VadfError::shape(
                "obs.image",
                expected,
                format!("{:?} {:?}", images.size(), images.kind()),
            ));
        }
        // DP: obs_encoder(x[:, :To].reshape(-1, ...)).reshape(B, -1); LeRobot:
        // cat([state, rgb_encoder(...)], -1).flatten(1)
        let x = images
            .f_to_device(self.vs.device())?
            .f_reshape([s[0] * to, 3, h, w])?;
        let f = encoder.forward(&x, train).map_err(DpUnetError::from)?;
        let f = f.f_reshape([s[0], to, encoder.feature_dim()])?;
        let parts = if encoder.state_first() {
            [state, f]
        } else {
            [f, state]
        };
        Ok(Tensor::f_cat(&parts, -1)?.f_reshape([s[0], self.cond_dim])?)
    }

    fn predict(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        _train: bool,
    ) -> Result<Tensor> {
        let s = sample.size();
        let (h, da) = (self.dims.horizon as i64, self.dims.action_dim as i64);
        if s.len() != 3 || s[1] != h || s[2] != da || s[0] < 1 {
            return Err(VadfError::shape(
                "sample",
                format!("[B, {h}, {da}] (B >= 1, horizon, action_dim)"),
                format!("{s:?}"),
            ));
        }
        if timesteps.size() != [s[0]] {
            return Err(VadfError::shape(
                "timesteps",
                format!("[{}] (one per sample)", s[0]),
                format!("{:?}", timesteps.size()),
            ));
        }
        if !matches!(timesteps.kind(), Kind::Int64 | Kind::Int) {
            return Err(VadfError::shape(
                "timesteps",
                "int64",
                format!("{:?}", timesteps.kind()),
            ));
        }
        let g = self.cond_dim;
        if cond.size() != [s[0], g] {
            return Err(VadfError::shape(
                "cond",
                format!("[{}, {g}] (what `encode` returns)", s[0]),
                format!("{:?}", cond.size()),
            ));
        }
        Ok(self.net.forward(sample, timesteps, Some(cond))?)
    }

    /// The FiLM terms of every step computed at once ([`ConditionalUnet1D::plan`]),
    /// unless they would take more than [`PLAN_MAX_BYTES`] (then per step).
    fn prepare(&self, cond: &Tensor, timesteps: &[i64]) -> Result<Box<dyn PreparedDenoiser + '_>> {
        let b = cond.size().first().copied().unwrap_or(0);
        if cond.size() != [b, self.cond_dim] || b < 1 {
            return Err(VadfError::shape(
                "cond",
                format!("[B, {}] (what `encode` returns)", self.cond_dim),
                format!("{:?}", cond.size()),
            ));
        }
        if self.net.plan_bytes(timesteps.len(), b) > PLAN_MAX_BYTES {
            return vadf_api::prepare_plain(self, cond, timesteps);
        }
        let plan = self.net.plan(timesteps, Some(cond), b)?;
        Ok(Box::new(Planned { unet: self, plan }))
    }
}

/// The most memory [`DpUnet::prepare`] spends on precomputed FiLM terms (64 MiB).
pub const PLAN_MAX_BYTES: u64 = 64 << 20;

/// A reverse process of a [`DpUnet`] with its FiLM terms precomputed.
struct Planned<'a> {
    unet: &'a DpUnet,
    plan: UnetPlan,
}

impl PreparedDenoiser for Planned<'_> {
    fn predict(&self, sample: &Tensor, step: usize) -> Result<Tensor> {
        let (h, da) = (
            self.unet.dims.horizon as i64,
            self.unet.dims.action_dim as i64,
        );
        let s = sample.size();
        if s.len() != 3 || s[1] != h || s[2] != da {
            return Err(VadfError::shape(
                "sample",
                format!("[B, {h}, {da}] (B as prepared, horizon, action_dim)"),
                format!("{s:?}"),
            ));
        }
        Ok(self.unet.net.forward_planned(sample, &self.plan, step)?)
    }
}

fn parse(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<DpUnetConfig> {
    let c: DpUnetConfig = ctx.parse(table)?;
    c.unet_config(&ctx.policy).map_err(|e| match e {
        DpUnetError::Config { key, message } => ctx.config_error(key, message),
        DpUnetError::Nn(vadf_nn::NnError::Config { key, message }) => {
            ctx.config_error(key, message)
        }
        DpUnetError::Vision(vadf_vision::VisionError::Config { key, message }) => {
            ctx.config_error("image_encoder", format!("`{key}`: {message}"))
        }
        other => other.into(),
    })?;
    Ok(c)
}

fn validate(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    parse(ctx, table).map(|_| ())
}

fn build(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Box<dyn Denoiser>> {
    let c = parse(ctx, table)?;
    Ok(Box::new(DpUnet::new(
        &c,
        &ctx.policy,
        ctx.device,
        ctx.seed,
    )?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "dp-unet",
        description: "DP-C: Diffusion Policy's ConditionalUnet1D, observations as FiLM global condition",
        validate,
        build: vadf_api::Constructor::Denoiser(build),
    }
}
