//! The building blocks of Diffusion Policy's 1-D U-Net, as in
//! `diffusion_policy/model/diffusion/{positional_embedding, conv1d_components,
//! conditional_unet1d}.py`, with PyTorch's default initialisation and the
//! same parameter names (each module's tch path mirrors its PyTorch
//! attribute path; tch joins path segments with `.`, exactly like a
//! PyTorch `state_dict`).
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// PyTorch's default `nn.Linear` / `nn.Conv1d` initialisation:
/// U(−1/√fan_in, 1/√fan_in) for weight and bias (kaiming_uniform with a = √5).
fn torch_uniform(fan_in: i64) -> nn::Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    nn::Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// `nn.Linear(in_dim, out_dim)` with PyTorch's initialisation.
pub fn linear(vs: &nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    let init = torch_uniform(in_dim);
    nn::linear(
        vs,
        in_dim,
        out_dim,
        nn::LinearConfig {
            ws_init: init,
            bs_init: Some(init),
            bias: true,
        },
    )
}

/// `nn.Conv1d(in_dim, out_dim, kernel, stride, padding)` with PyTorch's initialisation.
pub fn conv1d(
    vs: &nn::Path,
    in_dim: i64,
    out_dim: i64,
    kernel: i64,
    stride: i64,
    padding: i64,
) -> nn::Conv1D {
    let init = torch_uniform(in_dim * kernel);
    nn::conv1d(
        vs,
        in_dim,
        out_dim,
        kernel,
        nn::ConvConfig {
            stride,
            padding,
            ws_init: init,
            bs_init: init,
            ..Default::default()
        },
    )
}

/// `nn.Conv2d(in_dim, out_dim, kernel)` (stride 1, no padding) with PyTorch's initialisation.
pub fn conv2d(vs: &nn::Path, in_dim: i64, out_dim: i64, kernel: i64) -> nn::Conv2D {
    let init = torch_uniform(in_dim * kernel * kernel);
    nn::conv2d(
        vs,
        in_dim,
        out_dim,
        kernel,
        nn::ConvConfig {
            ws_init: init,
            bs_init: init,
            ..Default::default()
        },
    )
}

/// `nn.ConvTranspose1d(in_dim, out_dim, kernel, stride, padding)` with PyTorch's
/// initialisation (fan-in from the weight's second dimension, as PyTorch computes it).
pub fn conv_transpose1d(
    vs: &nn::Path,
    in_dim: i64,
    out_dim: i64,
    kernel: i64,
    stride: i64,
    padding: i64,
) -> nn::ConvTranspose1D {
    let init = torch_uniform(out_dim * kernel);
    nn::conv_transpose1d(
        vs,
        in_dim,
        out_dim,
        kernel,
        nn::ConvTransposeConfig {
            stride,
            padding,
            ws_init: init,
            bs_init: init,
            ..Default::default()
        },
    )
}

/// Sinusoidal embedding of a raw (integer) timestep:
/// `[sin(k·f_i), cos(k·f_i)]`, `f_i = exp(−i·ln(10⁴)/(half−1))`.
#[derive(Debug, Clone, Copy)]
pub struct SinusoidalPosEmb {
    dim: i64,
}

impl SinusoidalPosEmb {
    /// An embedding of width `dim` (even, at least 4).
    pub fn new(dim: i64) -> Self {
        SinusoidalPosEmb { dim }
    }

    /// Width of the embedding.
    pub fn dim(&self) -> i64 {
        self.dim
    }

    /// `x` `[B]` (any numeric kind) → `[B, dim]` float32.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let half = self.dim / 2;
        let scale = (10000f64).ln() / (half - 1) as f64;
        // torch.arange(half) * -scale: int64 times a Python float gives float32
        let freqs = (Tensor::arange(half, (Kind::Int64, x.device())) * -scale).exp();
        let emb = x.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
        Tensor::cat(&[emb.sin(), emb.cos()], -1)
    }
}

/// `Conv1d(k, padding k//2) → GroupNorm(n_groups) → Mish`; parameters under
/// `block.0` (conv) and `block.1` (norm).
#[derive(Debug)]
pub struct Conv1dBlock {
    conv: nn::Conv1D,
    norm: nn::GroupNorm,
}

impl Conv1dBlock {
    /// Registers the block under `vs`.
    pub fn new(vs: &nn::Path, in_dim: i64, out_dim: i64, kernel: i64, n_groups: i64) -> Self {
        let b = vs / "block";
        Conv1dBlock {
            conv: conv1d(&(&b / 0), in_dim, out_dim, kernel, 1, kernel / 2),
            norm: nn::group_norm(&b / 1, n_groups, out_dim, Default::default()),
        }
    }

    /// `[B, in, T]` → `[B, out, T]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.norm.forward(&self.conv.forward(x)).mish()
    }
}

/// Two [`Conv1dBlock`]s with FiLM conditioning between them and a residual
/// connection (1×1 conv when the channel count changes). Parameters:
/// `blocks.{0,1}.block.*`, `cond_encoder.1` (the Linear after Mish),
/// `residual_conv` (only when `in != out`).
#[derive(Debug)]
pub struct ConditionalResidualBlock1D {
    blocks: [Conv1dBlock; 2],
    cond_encoder: nn::Linear,
    residual_conv: Option<nn::Conv1D>,
    cond_predict_scale: bool,
    out_channels: i64,
}

impl ConditionalResidualBlock1D {
    /// Registers the block under `vs`. With `cond_predict_scale` the condition
    /// gives a per-channel scale and bias (`scale·x + bias`), otherwise a bias.
    pub fn new(
        vs: &nn::Path,
        in_dim: i64,
        out_dim: i64,
        cond_dim: i64,
        kernel: i64,
        n_groups: i64,
        cond_predict_scale: bool,
    ) -> Self {
        let blocks = vs / "blocks";
        let cond_channels = if cond_predict_scale {
            out_dim * 2
        } else {
            out_dim
        };
        ConditionalResidualBlock1D {
            blocks: [
                Conv1dBlock::new(&(&blocks / 0), in_dim, out_dim, kernel, n_groups),
                Conv1dBlock::new(&(&blocks / 1), out_dim, out_dim, kernel, n_groups),
            ],
            cond_encoder: linear(&(vs / "cond_encoder" / 1), cond_dim, cond_channels),
            residual_conv: (in_dim != out_dim)
                .then(|| conv1d(&(vs / "residual_conv"), in_dim, out_dim, 1, 1, 0)),
            cond_predict_scale,
            out_channels: out_dim,
        }
    }

    /// The FiLM terms of `cond` `[B, cond_dim]`: DP's `cond_encoder(cond)`
    /// (Mish, Linear) as a per-channel scale and bias, each `[B, out, 1]`.
    pub fn film(&self, cond: &Tensor) -> Film {
        let embed = self.cond_encoder.forward(&cond.mish()).unsqueeze(-1);
        if self.cond_predict_scale {
            let embed = embed.reshape([embed.size()[0], 2, self.out_channels, 1]);
            Film {
                scale: Some(embed.select(1, 0)),
                bias: embed.select(1, 1),
            }
        } else {
            Film {
                scale: None,
                bias: embed,
            }
        }
    }

    /// `x` `[B, in, T]` under FiLM terms from [`Self::film`] → `[B, out, T]`.
    pub fn forward_film(&self, x: &Tensor, film: &Film) -> Tensor {
        let out = self.blocks[0].forward(x);
        let out = match &film.scale {
            Some(scale) => scale * out + &film.bias,
            None => out + &film.bias,
        };
        let out = self.blocks[1].forward(&out);
        match &self.residual_conv {
            Some(c) => out + c.forward(x),
            None => out + x,
        }
    }

    /// `x` `[B, in, T]`, `cond` `[B, cond_dim]` → `[B, out, T]`.
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Tensor {
        self.forward_film(x, &self.film(cond))
    }

    /// Values per sample of this block's FiLM terms.
    pub fn film_width(&self) -> i64 {
        if self.cond_predict_scale {
            2 * self.out_channels
        } else {
            self.out_channels
        }
    }
}

/// A residual block's FiLM terms: `scale · x + bias` (`x + bias` without a scale).
#[derive(Debug)]
pub struct Film {
    /// Per-channel scale `[B, out, 1]`, with `cond_predict_scale`.
    pub scale: Option<Tensor>,
    /// Per-channel bias `[B, out, 1]`.
    pub bias: Tensor,
}

impl Film {
    /// Rows `start .. start + len` of the batch (views, no copy).
    pub fn rows(&self, start: i64, len: i64) -> Film {
        Film {
            scale: self.scale.as_ref().map(|s| s.narrow(0, start, len)),
            bias: self.bias.narrow(0, start, len),
        }
    }
}

/// `Conv1d(dim, dim, 3, stride 2, padding 1)` under `conv`: halves the length.
#[derive(Debug)]
pub struct Downsample1d {
    conv: nn::Conv1D,
}

impl Downsample1d {
    /// Registers the layer under `vs`.
    pub fn new(vs: &nn::Path, dim: i64) -> Self {
        Downsample1d {
            conv: conv1d(&(vs / "conv"), dim, dim, 3, 2, 1),
        }
    }

    /// `[B, C, T]` → `[B, C, ⌈T/2⌉]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.conv.forward(x)
    }
}

/// `ConvTranspose1d(dim, dim, 4, stride 2, padding 1)` under `conv`: doubles the length.
#[derive(Debug)]
pub struct Upsample1d {
    conv: nn::ConvTranspose1D,
}

impl Upsample1d {
    /// Registers the layer under `vs`.
    pub fn new(vs: &nn::Path, dim: i64) -> Self {
        Upsample1d {
            conv: conv_transpose1d(&(vs / "conv"), dim, dim, 4, 2, 1),
        }
    }

    /// `[B, C, T]` → `[B, C, 2T]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.conv.forward(x)
    }
}
