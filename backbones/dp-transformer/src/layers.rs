//! The torch.nn building blocks TransformerForDiffusion uses, written with tch
//! ops and named like PyTorch names their parameters, so a DP `state_dict`
//! maps onto the VarStore one to one.
use tch::{nn, Kind, Tensor};

/// `nn.Linear`: `weight [out, in]`, `bias [out]`.
#[derive(Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Tensor,
    /// `[out]`.
    pub bias: Tensor,
}

impl Linear {
    /// Creates `weight` and `bias` under `p` (zero-filled; see [`crate::init_weights`]).
    pub fn new(p: nn::Path, in_dim: i64, out_dim: i64) -> Self {
        Linear {
            weight: p.var("weight", &[out_dim, in_dim], nn::Init::Const(0.0)),
            bias: p.var("bias", &[out_dim], nn::Init::Const(0.0)),
        }
    }

    /// `x @ weight.T + bias`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.weight, Some(&self.bias))
    }
}

/// `nn.LayerNorm(dim)` with eps 1e-5.
#[derive(Debug)]
pub struct LayerNorm {
    /// `[dim]`, ones.
    pub weight: Tensor,
    /// `[dim]`, zeros.
    pub bias: Tensor,
    dim: i64,
}

impl LayerNorm {
    /// Creates `weight` (ones) and `bias` (zeros) under `p`.
    pub fn new(p: nn::Path, dim: i64) -> Self {
        LayerNorm {
            weight: p.var("weight", &[dim], nn::Init::Const(1.0)),
            bias: p.var("bias", &[dim], nn::Init::Const(0.0)),
            dim,
        }
    }

    /// Normalises over the last dimension.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.layer_norm([self.dim], Some(&self.weight), Some(&self.bias), 1e-5, true)
    }
}

/// `nn.MultiheadAttention(E, h, dropout, batch_first=True)`: packed
/// `in_proj_weight [3E, E]`, `in_proj_bias [3E]`, `out_proj.{weight,bias}`.
#[derive(Debug)]
pub struct MultiheadAttention {
    /// `[3E, E]`: rows `0..E` project queries, `E..2E` keys, `2E..3E` values.
    pub in_proj_weight: Tensor,
    /// `[3E]`.
    pub in_proj_bias: Tensor,
    /// Output projection.
    pub out_proj: Linear,
    n_emb: i64,
    n_head: i64,
    dropout: f64,
}

impl MultiheadAttention {
    /// Creates the attention parameters under `p`.
    pub fn new(p: nn::Path, n_emb: i64, n_head: i64, dropout: f64) -> Self {
        MultiheadAttention {
            in_proj_weight: p.var("in_proj_weight", &[3 * n_emb, n_emb], nn::Init::Const(0.0)),
            in_proj_bias: p.var("in_proj_bias", &[3 * n_emb], nn::Init::Const(0.0)),
            out_proj: Linear::new(&p / "out_proj", n_emb, n_emb),
            n_emb,
            n_head,
            dropout,
        }
    }

    fn heads(&self, x: &Tensor) -> Tensor {
        let (b, t, _) = x.size3().expect("3-d activations");
        x.view([b, t, self.n_head, self.n_emb / self.n_head])
            .transpose(1, 2)
    }

    /// Attention of `query [B, T, E]` over `kv [B, S, E]` with an additive
    /// float `mask [T, S]` (0 or -inf), as `F.multi_head_attention_forward`
    /// with `need_weights=False` computes it (scaled dot-product attention,
    /// dropout on the attention weights in training).
    pub fn forward(
        &self,
        query: &Tensor,
        kv: &Tensor,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let e = self.n_emb;
        let w = self.in_proj_weight.split(e, 0);
        let bias = self.in_proj_bias.split(e, 0);
        let q = query.linear(&w[0], Some(&bias[0]));
        let k = kv.linear(&w[1], Some(&bias[1]));
        let v = kv.linear(&w[2], Some(&bias[2]));
        let (b, t, _) = query.size3().expect("3-d activations");
        let p = if train { self.dropout } else { 0.0 };
        let y = Tensor::scaled_dot_product_attention(
            &self.heads(&q),
            &self.heads(&k),
            &self.heads(&v),
            mask,
            p,
            false,
            None,
            false,
        );
        let y = y.transpose(1, 2).contiguous().view([b, t, e]);
        self.out_proj.forward(&y)
    }
}

fn dropout(x: Tensor, p: f64, train: bool) -> Tensor {
    if train && p > 0.0 {
        x.dropout(p, true)
    } else {
        x
    }
}

/// The feed-forward block of a torch transformer layer:
/// `linear2(dropout(gelu(linear1(x))))`.
#[derive(Debug)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
}

impl FeedForward {
    fn new(p: &nn::Path, n_emb: i64) -> Self {
        FeedForward {
            linear1: Linear::new(p / "linear1", n_emb, 4 * n_emb),
            linear2: Linear::new(p / "linear2", 4 * n_emb, n_emb),
        }
    }

    fn forward(&self, x: &Tensor, p: f64, train: bool) -> Tensor {
        let h = self.linear1.forward(x).gelu("none");
        self.linear2.forward(&dropout(h, p, train))
    }
}

/// `nn.TransformerEncoderLayer(norm_first=True, activation='gelu',
/// dim_feedforward=4E, batch_first=True)`.
#[derive(Debug)]
pub struct EncoderLayer {
    self_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: f64,
}

impl EncoderLayer {
    /// Creates the layer under `p` (`self_attn.*`, `linear1/2.*`, `norm1/2.*`).
    pub fn new(p: nn::Path, n_emb: i64, n_head: i64, dropout: f64) -> Self {
        EncoderLayer {
            self_attn: MultiheadAttention::new(&p / "self_attn", n_emb, n_head, dropout),
            ff: FeedForward::new(&p, n_emb),
            norm1: LayerNorm::new(&p / "norm1", n_emb),
            norm2: LayerNorm::new(&p / "norm2", n_emb),
            dropout,
        }
    }

    /// `x + sa(norm1(x)); x + ff(norm2(x))`.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Tensor {
        let h = self.norm1.forward(x);
        let x = x + dropout(
            self.self_attn.forward(&h, &h, mask, train),
            self.dropout,
            train,
        );
        let h = self.norm2.forward(&x);
        &x + dropout(
            self.ff.forward(&h, self.dropout, train),
            self.dropout,
            train,
        )
    }
}

/// `nn.TransformerDecoderLayer(norm_first=True, activation='gelu',
/// dim_feedforward=4E, batch_first=True)`.
#[derive(Debug)]
pub struct DecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: f64,
}

impl DecoderLayer {
    /// Creates the layer under `p` (`self_attn.*`, `multihead_attn.*`,
    /// `linear1/2.*`, `norm1/2/3.*`).
    pub fn new(p: nn::Path, n_emb: i64, n_head: i64, dropout: f64) -> Self {
        DecoderLayer {
            self_attn: MultiheadAttention::new(&p / "self_attn", n_emb, n_head, dropout),
            multihead_attn: MultiheadAttention::new(&p / "multihead_attn", n_emb, n_head, dropout),
            ff: FeedForward::new(&p, n_emb),
            norm1: LayerNorm::new(&p / "norm1", n_emb),
            norm2: LayerNorm::new(&p / "norm2", n_emb),
            norm3: LayerNorm::new(&p / "norm3", n_emb),
            dropout,
        }
    }

    /// `x + sa(norm1(x)); x + mha(norm2(x), memory); x + ff(norm3(x))`.
    pub fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        tgt_mask: Option<&Tensor>,
        memory_mask: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let d = self.dropout;
        let h = self.norm1.forward(x);
        let x = x + dropout(self.self_attn.forward(&h, &h, tgt_mask, train), d, train);
        let h = self.norm2.forward(&x);
        let x = &x
            + dropout(
                self.multihead_attn.forward(&h, memory, memory_mask, train),
                d,
                train,
            );
        let h = self.norm3.forward(&x);
        &x + dropout(self.ff.forward(&h, d, train), d, train)
    }
}

/// Dropout that is the identity outside training or at `p == 0`.
pub fn maybe_dropout(x: Tensor, p: f64, train: bool) -> Tensor {
    dropout(x, p, train)
}

/// DP's `SinusoidalPosEmb(dim)` of integer timesteps `[B]` → `[B, dim]`:
/// frequencies `exp(-i ln(1e4) / (half - 1))`, output `[sin, cos]`.
pub fn sinusoidal_pos_emb(timesteps: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half - 1) as f64;
    let freqs = (Tensor::arange(half, (Kind::Float, timesteps.device())) * -scale).exp();
    let emb = timesteps.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
    Tensor::cat(&[emb.sin(), emb.cos()], -1)
}
