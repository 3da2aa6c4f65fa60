//! # vadf-dp-transformer
//!
//! DP-T: Diffusion Policy's `TransformerForDiffusion` (Chi et al.) as a VADF
//! [`Denoiser`], registered as the `dp-transformer` denoiser plugin.
//!
//! The network follows `diffusion_policy/model/diffusion/transformer_for_diffusion.py`:
//! input embedding `Linear(action_dim, n_emb)` plus learned positions; a
//! condition sequence `[time token, obs tokens]` (sinusoidal time embedding,
//! `cond_obs_emb` Linear, learned condition positions) passed through DP's MLP
//! encoder (or `n_cond_layers` transformer encoder layers); pre-norm decoder
//! layers (GELU, FFN 4×, dropout) with the causal target mask and DP's memory
//! mask (`t >= s - 1`); `ln_f` and a `head` Linear. Initialisation is DP's
//! `_init_weights` (N(0, 0.02) weights, zero biases, unit LayerNorms), drawn
//! from a seeded ChaCha8 stream so it is the same on every machine.
//!
//! Variables are named exactly like the keys of a DP policy `state_dict`
//! (`model.input_emb.weight`, `model.decoder.layers.3.multihead_attn.in_proj_weight`,
//! ...), so DP weights import by name ([`DpTransformer::load_state_dict`]).
#![warn(missing_docs)]

pub mod layers;
pub mod model;

use std::collections::HashMap;
use std::path::Path;

use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device, Kind, Tensor};
use vadf_api::{BuildContext, Denoiser, ObsBatch, PolicyDims, VadfError};

pub use model::{TransformerConfig, TransformerForDiffusion};
pub use vadf_nn::LoadReport;

/// The plugin name users write as `kind = "dp-transformer"`.
pub const PLUGIN_NAME: &str = "dp-transformer";
/// Prefix of the model's variables, as in a DP policy `state_dict`.
pub const PREFIX: &str = "model";

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum DpTransformerError {
    /// A configuration value is not usable.
    #[error("`{key}`: {message}")]
    Config {
        /// The parameter.
        key: String,
        /// What is wrong and what is valid.
        message: String,
    },
    /// An input tensor has the wrong shape or type.
    #[error("{tensor}: expected {expected}, found {found}")]
    Shape {
        /// Which input.
        tensor: String,
        /// Expected shape.
        expected: String,
        /// Found shape.
        found: String,
    },
    /// Imported weights do not fit the model (the report names each tensor
    /// missing, unexpected, mis-shaped or of another dtype).
    #[error(
        "DP-T: {0}; names are DP policy state_dict keys such as \
         `model.input_emb.weight` (a bare TransformerForDiffusion state_dict needs the \
         `model.` prefix), other shapes mean another configuration: check horizon, \
         n_obs_steps, state/action dims, n_emb, n_layer"
    )]
    Weights(#[source] vadf_nn::NnError),
    /// libtorch failed (reading a file, a kernel).
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

impl From<DpTransformerError> for VadfError {
    fn from(e: DpTransformerError) -> Self {
        VadfError::plugin("vadf-dp-transformer", e)
    }
}

/// The `dp-transformer` plugin's TOML table. Dimensions (`action_dim`,
/// `state_dim`, `horizon`, `n_obs_steps`) come from the policy section.
/// Defaults are DP's Push-T low-dim values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DpTransformerParams {
    /// Decoder layers (8).
    pub n_layer: i64,
    /// Attention heads (4).
    pub n_head: i64,
    /// Embedding width (256).
    pub n_emb: i64,
    /// Dropout after the embeddings (0.0).
    pub p_drop_emb: f64,
    /// Dropout inside attention and feed-forward blocks (0.01).
    pub p_drop_attn: f64,
    /// Causal target mask and memory mask (true).
    pub causal_attn: bool,
    /// Timestep as a condition token (true; required with obs as condition).
    pub time_as_cond: bool,
    /// Observations as condition tokens (true; the only mode the
    /// `Denoiser` trait supports, since DP's alternative inpaints obs into the sample).
    pub obs_as_cond: bool,
    /// Transformer encoder layers over the condition; 0 = DP's MLP encoder (0).
    pub n_cond_layers: i64,
    /// Optional safetensors file with DP state_dict names to start from
    /// (relative to the config file).
    pub weights: Option<String>,
}

impl Default for DpTransformerParams {
    fn default() -> Self {
        DpTransformerParams {
            n_layer: 8,
            n_head: 4,
            n_emb: 256,
            p_drop_emb: 0.0,
            p_drop_attn: 0.01,
            causal_attn: true,
            time_as_cond: true,
            obs_as_cond: true,
            n_cond_layers: 0,
            weights: None,
        }
    }
}

impl DpTransformerParams {
    /// The network configuration for `policy` dims.
    pub fn to_config(&self, policy: &PolicyDims) -> Result<TransformerConfig, DpTransformerError> {
        if !self.obs_as_cond {
            return Err(DpTransformerError::Config {
                key: "obs_as_cond".into(),
                message: "false is not supported: DP then inpaints observations into the \
                          noisy sample, which the Denoiser interface does not do; use true"
                    .into(),
            });
        }
        let cfg = TransformerConfig {
            input_dim: policy.action_dim as i64,
            output_dim: policy.action_dim as i64,
            horizon: policy.horizon as i64,
            n_obs_steps: policy.n_obs_steps as i64,
            cond_dim: policy.state_dim as i64,
            n_layer: self.n_layer,
            n_head: self.n_head,
            n_emb: self.n_emb,
            p_drop_emb: self.p_drop_emb,
            p_drop_attn: self.p_drop_attn,
            causal_attn: self.causal_attn,
            time_as_cond: self.time_as_cond,
            n_cond_layers: self.n_cond_layers,
        };
        cfg.check()?;
        Ok(cfg)
    }
}

/// DP's `_init_weights`, from a seeded stream: N(0, 0.02) for Linear and
/// attention projection weights and both position embeddings (`cond_pos_emb`
/// only when obs are a condition, else zeros), zeros for biases, ones/zeros
/// for LayerNorms. Variables are visited in name order.
pub fn init_weights(vs: &VarStore, cfg: &TransformerConfig, seed: u64) {
    let mut rng = vadf_api::rng::seeded(seed);
    let normal = Normal::new(0.0f32, 0.02).expect("valid normal");
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    tch::no_grad(|| {
        for (name, mut var) in vars {
            let segs: Vec<&str> = name.split('.').collect();
            let last = segs[segs.len() - 1];
            let owner = if segs.len() >= 2 {
                segs[segs.len() - 2]
            } else {
                ""
            };
            let is_norm = owner.starts_with("norm") || owner == "ln_f";
            if last == "bias" || last == "in_proj_bias" {
                let _ = var.fill_(0.0);
            } else if is_norm && last == "weight" {
                let _ = var.fill_(1.0);
            } else if last == "cond_pos_emb" && !cfg.obs_as_cond() {
                let _ = var.fill_(0.0);
            } else {
                let n = var.numel();
                let v: Vec<f32> = (0..n).map(|_| normal.sample(&mut rng)).collect();
                let t = Tensor::from_slice(&v).view(var.size().as_slice());
                var.copy_(&t);
            }
        }
    });
}

/// Whether a DP policy `state_dict` key is one of this model's weights: under
/// `model.`, except the buffers DP registers there (`mask`, `memory_mask`,
/// `_dummy_variable`). Everything else (those buffers, `normalizer.*`) is
/// no weight.
pub fn is_weight_name(name: &str) -> bool {
    name.strip_prefix(PREFIX)
        .and_then(|r| r.strip_prefix('.'))
        .is_some_and(|r| !matches!(r, "mask" | "memory_mask" | "_dummy_variable"))
}

/// The DP-T denoiser: a [`TransformerForDiffusion`] in its own [`VarStore`].
///
/// * [`Denoiser::encode`] returns the normalised observation tokens
///   `[B, n_obs_steps, state_dim]` (the first `n_obs_steps` of the window, as
///   DP's `nobs[:, :To]`).
/// * [`Denoiser::predict`] takes them as `cond` and returns ε (or x₀) `[B, horizon, action_dim]`.
#[derive(Debug)]
pub struct DpTransformer {
    vs: VarStore,
    model: TransformerForDiffusion,
    cfg: TransformerConfig,
}

fn shape_err(tensor: &str, expected: String, t: &Tensor) -> DpTransformerError {
    DpTransformerError::Shape {
        tensor: tensor.into(),
        expected,
        found: format!("{:?} {:?}", t.size(), t.kind()),
    }
}

impl DpTransformer {
    /// Builds the network on `device` with DP's initialisation drawn from `seed`.
    pub fn new(
        cfg: TransformerConfig,
        device: Device,
        seed: u64,
    ) -> Result<Self, DpTransformerError> {
        let vs = VarStore::new(device);
        let model = TransformerForDiffusion::new(vs.root() / PREFIX, &cfg)?;
        init_weights(&vs, &cfg, seed);
        Ok(DpTransformer { vs, model, cfg })
    }

    /// Builds from the plugin's table and the policy dims in `ctx`, loading
    /// `weights` when given.
    pub fn from_params(ctx: &BuildContext, params: &DpTransformerParams) -> vadf_api::Result<Self> {
        let cfg = params
            .to_config(&ctx.policy)
            .map_err(|e| config_error(ctx, e))?;
        let mut d = DpTransformer::new(cfg, ctx.device, ctx.seed)?;
        if let Some(w) = &params.weights {
            d.load_safetensors(ctx.resolve_path(w))?;
        }
        Ok(d)
    }

    /// The network configuration.
    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    /// The network.
    pub fn model(&self) -> &TransformerForDiffusion {
        &self.model
    }

    /// Number of scalar parameters (DP's `sum(p.numel() for p in parameters())`).
    pub fn num_parameters(&self) -> i64 {
        self.vs
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum()
    }

    /// Names of the variables DP's `get_optim_groups` puts in the weight-decay
    /// group (Linear and attention projection weights); the rest (biases,
    /// LayerNorm weights, position embeddings) get no weight decay.
    pub fn weight_decay_names(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .vs
            .variables()
            .into_keys()
            .filter(|n| {
                let segs: Vec<&str> = n.split('.').collect();
                let last = segs[segs.len() - 1];
                let owner = segs[segs.len() - 2];
                last.ends_with("weight") && !(owner.starts_with("norm") || owner == "ln_f")
            })
            .collect();
        v.sort();
        v
    }

    /// Copies every model variable from `tensors` (keys are DP policy
    /// state_dict names, `model.*`; the keys that are no weight, see
    /// [`is_weight_name`], are only listed in [`LoadReport::unused`]).
    /// Errors, before changing anything, naming each missing, unexpected,
    /// mis-shaped (both shapes) or wrongly typed tensor.
    pub fn load_state_dict(
        &mut self,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<LoadReport, DpTransformerError> {
        let source: Vec<(String, Tensor)> = tensors
            .iter()
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect();
        vadf_nn::load_strict(&self.vs, &source, |n| !is_weight_name(n))
            .map_err(DpTransformerError::Weights)
    }

    /// [`DpTransformer::load_state_dict`] from a safetensors file.
    pub fn load_safetensors(&mut self, path: impl AsRef<Path>) -> vadf_api::Result<LoadReport> {
        let path = path.as_ref();
        if !path.is_file() {
            return Err(VadfError::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "weights file not found"),
            ));
        }
        let map: HashMap<String, Tensor> = Tensor::read_safetensors(path)
            .map_err(|e| VadfError::invalid(format!("weights {}", path.display()), e.to_string()))?
            .into_iter()
            .collect();
        Ok(self.load_state_dict(&map)?)
    }

    fn check_inputs(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
    ) -> Result<(), DpTransformerError> {
        let c = &self.cfg;
        let s = sample.size();
        if s.len() != 3 || s[1] != c.horizon || s[2] != c.input_dim || !sample.is_floating_point() {
            return Err(shape_err(
                "sample",
                format!(
                    "[B, {}, {}] float (batch, horizon, action_dim)",
                    c.horizon, c.input_dim
                ),
                sample,
            ));
        }
        let b = s[0];
        let ts = timesteps.size();
        let int = matches!(
            timesteps.kind(),
            Kind::Int64 | Kind::Int | Kind::Int16 | Kind::Int8 | Kind::Uint8
        );
        if !(ts == [b] || ts.is_empty()) || !int {
            return Err(shape_err("timesteps", format!("[{b}] int64"), timesteps));
        }
        let cs = cond.size();
        if cs.len() != 3 || cs[0] != b || cs[1] != c.n_obs_steps || cs[2] != c.cond_dim {
            return Err(shape_err(
                "cond",
                format!(
                    "[{b}, {}, {}] (batch, n_obs_steps, state_dim), as encode returns",
                    c.n_obs_steps, c.cond_dim
                ),
                cond,
            ));
        }
        Ok(())
    }
}

impl Denoiser for DpTransformer {
    fn var_store(&self) -> &VarStore {
        &self.vs
    }

    fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    fn encode(&self, obs: &ObsBatch, _train: bool) -> vadf_api::Result<Tensor> {
        let c = &self.cfg;
        let s = obs.state.size();
        if s.len() != 3 || s[1] < c.n_obs_steps || s[2] != c.cond_dim {
            return Err(shape_err(
                "obs.state",
                format!(
                    "[B, >= {}, {}] (batch, obs steps, state_dim)",
                    c.n_obs_steps, c.cond_dim
                ),
                &obs.state,
            )
            .into());
        }
        Ok(obs
            .state
            .narrow(1, 0, c.n_obs_steps)
            .to_kind(Kind::Float)
            .to_device(self.vs.device()))
    }

    fn predict(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> vadf_api::Result<Tensor> {
        self.check_inputs(sample, timesteps, cond)?;
        Ok(self.model.forward(sample, timesteps, Some(cond), train))
    }
}

fn config_error(ctx: &BuildContext, e: DpTransformerError) -> VadfError {
    match e {
        DpTransformerError::Config { key, message } => ctx.config_error(&key, message),
        other => other.into(),
    }
}

fn parse_checked(
    ctx: &BuildContext,
    table: &vadf_api::toml::Table,
) -> vadf_api::Result<DpTransformerParams> {
    let p: DpTransformerParams = ctx.parse(table)?;
    ctx.check_range("n_layer", p.n_layer, 1, 64)?;
    ctx.check_range("n_head", p.n_head, 1, 64)?;
    ctx.check_range("n_emb", p.n_emb, 4, 8192)?;
    ctx.check_range("n_cond_layers", p.n_cond_layers, 0, 64)?;
    ctx.check_range("p_drop_emb", p.p_drop_emb, 0.0, 0.99)?;
    ctx.check_range("p_drop_attn", p.p_drop_attn, 0.0, 0.99)?;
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
    Ok(Box::new(DpTransformer::from_params(ctx, &p)?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: PLUGIN_NAME,
        description: "DP-T: Diffusion Policy's TransformerForDiffusion (obs tokens as condition)",
        validate,
        build: vadf_api::Constructor::Denoiser(build),
    }
}
