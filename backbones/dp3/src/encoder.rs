//! DP3's observation encoder (`DP3Encoder` with `PointNetEncoderXYZ`,
//! `use_layernorm: true`, `final_norm: layernorm`), parameters named as in a
//! DP3 policy `state_dict` (`obs_encoder.extractor.mlp.0.weight`, ...).
use tch::{nn, Tensor};

/// `nn.Linear` with PyTorch's names.
#[derive(Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Tensor,
    /// `[out]`.
    pub bias: Tensor,
}

impl Linear {
    /// Creates `weight`/`bias` under `p` (zeros until [`crate::init_torch_default`]).
    pub fn new(p: nn::Path, i: i64, o: i64) -> Self {
        Linear {
            weight: p.var("weight", &[o, i], nn::Init::Const(0.0)),
            bias: p.var("bias", &[o], nn::Init::Const(0.0)),
        }
    }

    /// `x @ W.T + b`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.weight, Some(&self.bias))
    }
}

/// `nn.LayerNorm(dim)`, eps 1e-5.
#[derive(Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    dim: i64,
}

impl LayerNorm {
    /// Creates `weight` (ones) / `bias` (zeros) under `p`.
    pub fn new(p: nn::Path, dim: i64) -> Self {
        LayerNorm {
            weight: p.var("weight", &[dim], nn::Init::Const(1.0)),
            bias: p.var("bias", &[dim], nn::Init::Const(0.0)),
            dim,
        }
    }

    /// Normalises the last dimension.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.layer_norm([self.dim], Some(&self.weight), Some(&self.bias), 1e-5, true)
    }
}

/// Shape options of [`Dp3Encoder`] (DP3's `dp3.yaml` defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderConfig {
    /// Low-dimensional state size per step (`agent_pos`).
    pub state_dim: i64,
    /// Point-feature width after the projection (`encoder_output_dim`, 64).
    pub out_channels: i64,
    /// LayerNorm after each point-MLP Linear (true).
    pub use_layernorm: bool,
    /// LayerNorm after the projection (`final_norm: layernorm`, true).
    pub final_layernorm: bool,
    /// State MLP sizes; the last is its output width (`[64, 64]`).
    pub state_mlp_size: Vec<i64>,
}

impl EncoderConfig {
    /// DP3's defaults for a state of `state_dim`.
    pub fn dp3(state_dim: i64) -> Self {
        EncoderConfig {
            state_dim,
            out_channels: 64,
            use_layernorm: true,
            final_layernorm: true,
            state_mlp_size: vec![64, 64],
        }
    }

    /// Features per observation step: point features + state features (128 by default).
    pub fn output_dim(&self) -> i64 {
        self.out_channels + self.state_mlp_size.last().copied().unwrap_or(0)
    }
}

/// PointNet over xyz: per point Linear(3,64)→LN→ReLU→Linear(64,128)→LN→ReLU→
/// Linear(128,256)→LN→ReLU, max over points, Linear(256, out)+LN.
#[derive(Debug)]
pub struct PointNetEncoderXyz {
    mlp: Vec<(Linear, Option<LayerNorm>)>,
    projection: Linear,
    final_norm: Option<LayerNorm>,
}

impl PointNetEncoderXyz {
    /// Creates the extractor under `p` (DP3 names: `mlp.{0,3,6}` Linear,
    /// `mlp.{1,4,7}` LayerNorm, `final_projection.0` / `.1` or `final_projection`).
    pub fn new(p: nn::Path, cfg: &EncoderConfig) -> Self {
        let ch = [3i64, 64, 128, 256];
        let mlp = (0..3)
            .map(|i| {
                let lin = Linear::new(&p / "mlp" / (3 * i), ch[i], ch[i + 1]);
                let ln = cfg
                    .use_layernorm
                    .then(|| LayerNorm::new(&p / "mlp" / (3 * i + 1), ch[i + 1]));
                (lin, ln)
            })
            .collect();
        let (projection, final_norm) = if cfg.final_layernorm {
            (
                Linear::new(&p / "final_projection" / 0, 256, cfg.out_channels),
                Some(LayerNorm::new(
                    &p / "final_projection" / 1,
                    cfg.out_channels,
                )),
            )
        } else {
            (
                Linear::new(&p / "final_projection", 256, cfg.out_channels),
                None,
            )
        };
        PointNetEncoderXyz {
            mlp,
            projection,
            final_norm,
        }
    }

    /// `points [M, N, 3]` → `[M, out_channels]`.
    pub fn forward(&self, points: &Tensor) -> Tensor {
        let mut x = points.shallow_clone();
        for (lin, ln) in &self.mlp {
            x = lin.forward(&x);
            if let Some(ln) = ln {
                x = ln.forward(&x);
            }
            x = x.relu();
        }
        let x = x.amax([1], false);
        let x = self.projection.forward(&x);
        match &self.final_norm {
            Some(ln) => ln.forward(&x),
            None => x,
        }
    }
}

/// DP3's `DP3Encoder`: point features concatenated with a state MLP's features.
#[derive(Debug)]
pub struct Dp3Encoder {
    cfg: EncoderConfig,
    extractor: PointNetEncoderXyz,
    state_mlp: Vec<Linear>,
}

impl Dp3Encoder {
    /// Creates the encoder under `p` (`extractor.*`, `state_mlp.{0,2,..}`).
    pub fn new(p: nn::Path, cfg: &EncoderConfig) -> Self {
        let extractor = PointNetEncoderXyz::new(&p / "extractor", cfg);
        let mut dims = vec![cfg.state_dim];
        dims.extend(&cfg.state_mlp_size);
        let state_mlp = (0..dims.len() - 1)
            .map(|i| Linear::new(&p / "state_mlp" / (2 * i), dims[i], dims[i + 1]))
            .collect();
        Dp3Encoder {
            cfg: cfg.clone(),
            extractor,
            state_mlp,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// `points [M, N, 3]`, `state [M, D]` → `[M, out_channels + state_out]`.
    pub fn forward(&self, points: &Tensor, state: &Tensor) -> Tensor {
        let pn = self.extractor.forward(points);
        let mut s = state.shallow_clone();
        let last = self.state_mlp.len() - 1;
        for (i, l) in self.state_mlp.iter().enumerate() {
            s = l.forward(&s);
            if i < last {
                s = s.relu();
            }
        }
        Tensor::cat(&[pn, s], -1)
    }
}
