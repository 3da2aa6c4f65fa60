//! `TransformerForDiffusion`, transcribed from Diffusion Policy's
//! `diffusion_policy/model/diffusion/transformer_for_diffusion.py`.
use serde::{Deserialize, Serialize};
use tch::{nn, Kind, Tensor};

use crate::layers::{
    maybe_dropout, sinusoidal_pos_emb, DecoderLayer, EncoderLayer, LayerNorm, Linear,
};
use crate::DpTransformerError;

/// Every constructor argument of DP's `TransformerForDiffusion`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformerConfig {
    /// Size of one input token (`action_dim` when obs are a condition).
    pub input_dim: i64,
    /// Size of one output token.
    pub output_dim: i64,
    /// Tokens of the action chunk.
    pub horizon: i64,
    /// Observation tokens of the condition.
    pub n_obs_steps: i64,
    /// Size of one observation token; 0 means no observation condition.
    pub cond_dim: i64,
    /// Decoder (or encoder-only) layers.
    pub n_layer: i64,
    /// Attention heads.
    pub n_head: i64,
    /// Embedding width.
    pub n_emb: i64,
    /// Dropout after the embeddings.
    pub p_drop_emb: f64,
    /// Dropout inside the transformer layers.
    pub p_drop_attn: f64,
    /// Causal target mask and DP's memory mask.
    pub causal_attn: bool,
    /// Timestep as a condition token (otherwise BERT-style encoder only).
    pub time_as_cond: bool,
    /// Transformer encoder layers over the condition; 0 uses DP's MLP encoder.
    pub n_cond_layers: i64,
}

impl TransformerConfig {
    /// DP's Push-T low-dim configuration
    /// (`train_diffusion_transformer_lowdim_pusht_workspace.yaml`):
    /// action 2, obs 20, horizon 16, 2 obs steps, 8 layers, 4 heads, 256 wide.
    pub fn pusht_lowdim() -> Self {
        TransformerConfig {
            input_dim: 2,
            output_dim: 2,
            horizon: 16,
            n_obs_steps: 2,
            cond_dim: 20,
            n_layer: 8,
            n_head: 4,
            n_emb: 256,
            p_drop_emb: 0.0,
            p_drop_attn: 0.01,
            causal_attn: true,
            time_as_cond: true,
            n_cond_layers: 0,
        }
    }

    /// Whether observations are condition tokens (DP: `cond_dim > 0`).
    pub fn obs_as_cond(&self) -> bool {
        self.cond_dim > 0
    }

    /// Tokens of the main trunk (`horizon`, plus one time token in the encoder-only variant).
    pub fn t(&self) -> i64 {
        if self.time_as_cond {
            self.horizon
        } else {
            self.horizon + 1
        }
    }

    /// Condition tokens: the time token plus `n_obs_steps` obs tokens.
    pub fn t_cond(&self) -> i64 {
        let mut t = if self.time_as_cond { 1 } else { 0 };
        if self.obs_as_cond() {
            t += self.n_obs_steps;
        }
        t
    }

    /// Checks what DP asserts and what the layers need.
    pub fn check(&self) -> Result<(), DpTransformerError> {
        let bad = |key: &str, msg: String| {
            Err(DpTransformerError::Config {
                key: key.into(),
                message: msg,
            })
        };
        for (k, v) in [
            ("input_dim", self.input_dim),
            ("output_dim", self.output_dim),
            ("horizon", self.horizon),
            ("n_obs_steps", self.n_obs_steps),
            ("n_layer", self.n_layer),
            ("n_head", self.n_head),
            ("n_emb", self.n_emb),
        ] {
            if v < 1 {
                return bad(k, format!("{v}; must be at least 1"));
            }
        }
        if self.cond_dim < 0 || self.n_cond_layers < 0 {
            return bad(
                "cond_dim",
                "cond_dim and n_cond_layers cannot be negative".into(),
            );
        }
        if self.n_emb % self.n_head != 0 {
            return bad(
                "n_head",
                format!(
                    "n_emb {} is not divisible by n_head {}",
                    self.n_emb, self.n_head
                ),
            );
        }
        if self.n_emb < 4 || self.n_emb % 2 != 0 {
            return bad(
                "n_emb",
                format!(
                    "{}; the sinusoidal time embedding needs an even width of at least 4",
                    self.n_emb
                ),
            );
        }
        if self.obs_as_cond() && !self.time_as_cond {
            return bad(
                "time_as_cond",
                "obs as condition needs time_as_cond = true (DP asserts this)".into(),
            );
        }
        for (k, v) in [
            ("p_drop_emb", self.p_drop_emb),
            ("p_drop_attn", self.p_drop_attn),
        ] {
            if !(0.0..1.0).contains(&v) {
                return bad(k, format!("{v}; valid: 0 <= p < 1"));
            }
        }
        Ok(())
    }
}

/// The condition encoder: DP's MLP (`Linear, Mish, Linear`) or transformer encoder layers.
#[derive(Debug)]
enum CondEncoder {
    Mlp(Linear, Linear),
    Layers(Vec<EncoderLayer>),
}

/// The trunk: decoder over condition memory, or encoder only (BERT).
#[derive(Debug)]
enum Trunk {
    Decoder {
        cond_pos_emb: Tensor,
        encoder: CondEncoder,
        layers: Vec<DecoderLayer>,
    },
    EncoderOnly(Vec<EncoderLayer>),
}

/// DP's `TransformerForDiffusion` network. Parameters live under the
/// [`nn::Path`] it was built on, named as in DP's `state_dict` (relative to
/// the model: `input_emb.weight`, `decoder.layers.0.self_attn.in_proj_weight`, ...).
#[derive(Debug)]
pub struct TransformerForDiffusion {
    cfg: TransformerConfig,
    input_emb: Linear,
    pos_emb: Tensor,
    cond_obs_emb: Option<Linear>,
    trunk: Trunk,
    ln_f: LayerNorm,
    head: Linear,
    mask: Option<Tensor>,
    memory_mask: Option<Tensor>,
}

/// Additive float mask: 0 where `allowed`, -inf elsewhere.
fn additive(allowed: &Tensor) -> Tensor {
    Tensor::zeros(allowed.size(), (Kind::Float, allowed.device()))
        .masked_fill(&allowed.logical_not(), f64::NEG_INFINITY)
}

impl TransformerForDiffusion {
    /// Builds the network under `p`; call [`crate::init_weights`] afterwards
    /// for DP's `_init_weights` (parameters start as zeros / LayerNorm ones).
    pub fn new(p: nn::Path, cfg: &TransformerConfig) -> Result<Self, DpTransformerError> {
        cfg.check()?;
        let e = cfg.n_emb;
        let (t, t_cond) = (cfg.t(), cfg.t_cond());
        let input_emb = Linear::new(&p / "input_emb", cfg.input_dim, e);
        let pos_emb = p.var("pos_emb", &[1, t, e], nn::Init::Const(0.0));
        let cond_obs_emb = cfg
            .obs_as_cond()
            .then(|| Linear::new(&p / "cond_obs_emb", cfg.cond_dim, e));
        let trunk = if t_cond > 0 {
            let cond_pos_emb = p.var("cond_pos_emb", &[1, t_cond, e], nn::Init::Const(0.0));
            let enc = &p / "encoder";
            let encoder = if cfg.n_cond_layers > 0 {
                CondEncoder::Layers(
                    (0..cfg.n_cond_layers)
                        .map(|i| {
                            EncoderLayer::new(&enc / "layers" / i, e, cfg.n_head, cfg.p_drop_attn)
                        })
                        .collect(),
                )
            } else {
                CondEncoder::Mlp(
                    Linear::new(&enc / 0, e, 4 * e),
                    Linear::new(&enc / 2, 4 * e, e),
                )
            };
            let dec = &p / "decoder" / "layers";
            let layers = (0..cfg.n_layer)
                .map(|i| DecoderLayer::new(&dec / i, e, cfg.n_head, cfg.p_drop_attn))
                .collect();
            Trunk::Decoder {
                cond_pos_emb,
                encoder,
                layers,
            }
        } else {
            let enc = &p / "encoder" / "layers";
            Trunk::EncoderOnly(
                (0..cfg.n_layer)
                    .map(|i| EncoderLayer::new(&enc / i, e, cfg.n_head, cfg.p_drop_attn))
                    .collect(),
            )
        };
        let dev = p.device();
        let (mask, memory_mask) = if cfg.causal_attn {
            let mask = additive(
                &Tensor::ones([t, t], (Kind::Float, dev))
                    .triu(0)
                    .transpose(0, 1)
                    .eq(1),
            );
            let memory_mask = (cfg.time_as_cond && cfg.obs_as_cond()).then(|| {
                let tt = Tensor::arange(t, (Kind::Int64, dev)).unsqueeze(1);
                let ss = Tensor::arange(t_cond, (Kind::Int64, dev)).unsqueeze(0);
                // t >= s - 1: time is the first condition token.
                additive(&tt.ge_tensor(&(ss - 1)))
            });
            (Some(mask), memory_mask)
        } else {
            (None, None)
        };
        Ok(TransformerForDiffusion {
            cfg: cfg.clone(),
            input_emb,
            pos_emb,
            cond_obs_emb,
            trunk,
            ln_f: LayerNorm::new(&p / "ln_f", e),
            head: Linear::new(&p / "head", e, cfg.output_dim),
            mask,
            memory_mask,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    /// The causal target mask `[T, T]` (DP's `mask` buffer), when causal.
    pub fn mask(&self) -> Option<&Tensor> {
        self.mask.as_ref()
    }

    /// The memory mask `[T, T_cond]` (DP's `memory_mask` buffer), when causal with obs condition.
    pub fn memory_mask(&self) -> Option<&Tensor> {
        self.memory_mask.as_ref()
    }

    /// DP's `forward(sample [B, T, input_dim], timestep [B], cond [B, To, cond_dim])`
    /// → `[B, T, output_dim]`. Shapes are checked by the caller
    /// ([`crate::DpTransformer`]); `train` enables dropout.
    pub fn forward(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let cfg = &self.cfg;
        let b = sample.size()[0];
        let timesteps = if timesteps.dim() == 0 {
            timesteps.unsqueeze(0)
        } else {
            timesteps.shallow_clone()
        };
        let timesteps = timesteps.expand([b], false);
        let time_emb = sinusoidal_pos_emb(&timesteps, cfg.n_emb).unsqueeze(1);
        let input_emb = self.input_emb.forward(sample);
        let x = match &self.trunk {
            Trunk::EncoderOnly(layers) => {
                let tok = Tensor::cat(&[time_emb, input_emb], 1);
                let t = tok.size()[1];
                let mut x =
                    maybe_dropout(&tok + self.pos_emb.narrow(1, 0, t), cfg.p_drop_emb, train);
                for l in layers {
                    x = l.forward(&x, self.mask.as_ref(), train);
                }
                x.narrow(1, 1, t - 1)
            }
            Trunk::Decoder {
                cond_pos_emb,
                encoder,
                layers,
            } => {
                let mut cond_emb = time_emb;
                if let (Some(lin), Some(c)) = (&self.cond_obs_emb, cond) {
                    cond_emb = Tensor::cat(&[cond_emb, lin.forward(c)], 1);
                }
                let tc = cond_emb.size()[1];
                let x = maybe_dropout(
                    &cond_emb + cond_pos_emb.narrow(1, 0, tc),
                    cfg.p_drop_emb,
                    train,
                );
                let memory = match encoder {
                    CondEncoder::Mlp(l1, l2) => l2.forward(&l1.forward(&x).mish()),
                    CondEncoder::Layers(ls) => {
                        let mut x = x;
                        for l in ls {
                            x = l.forward(&x, None, train);
                        }
                        x
                    }
                };
                let t = input_emb.size()[1];
                let mut x = maybe_dropout(
                    &input_emb + self.pos_emb.narrow(1, 0, t),
                    cfg.p_drop_emb,
                    train,
                );
                for l in layers {
                    x = l.forward(
                        &x,
                        &memory,
                        self.mask.as_ref(),
                        self.memory_mask.as_ref(),
                        train,
                    );
                }
                x
            }
        };
        self.head.forward(&self.ln_f.forward(&x))
    }
}
