//! Diffusion Policy's `ConditionalUnet1D` (global conditioning; no local cond).
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::layers::{
    conv1d, linear, ConditionalResidualBlock1D, Conv1dBlock, Downsample1d, Film, SinusoidalPosEmb,
    Upsample1d,
};
use crate::NnError;

/// A shape error about `tensor`.
fn shape_err(tensor: &str, expected: String, found: String) -> Result<(), NnError> {
    Err(NnError::Shape {
        tensor: tensor.into(),
        expected,
        found,
    })
}

/// Shape of a [`ConditionalUnet1D`]; names and defaults follow DP's constructor.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// Channels of the denoised sequence (the action size).
    pub input_dim: i64,
    /// Size of the global condition appended to the timestep embedding (`None`: none).
    pub global_cond_dim: Option<i64>,
    /// Width of the timestep embedding (DP: 256).
    pub diffusion_step_embed_dim: i64,
    /// Channels per level (DP: `[256, 512, 1024]`).
    pub down_dims: Vec<i64>,
    /// Convolution kernel size (DP-C low-dim: 5).
    pub kernel_size: i64,
    /// GroupNorm groups of the residual blocks (DP: 8). The final block always uses 8, as DP does.
    pub n_groups: i64,
    /// FiLM with scale and bias (true) or bias only.
    pub cond_predict_scale: bool,
}

impl UnetConfig {
    /// The Push-T low-dim DP-C network (65,783,298 parameters with `global_cond_dim = 40`).
    pub fn dp_c(input_dim: i64, global_cond_dim: i64) -> Self {
        UnetConfig {
            input_dim,
            global_cond_dim: Some(global_cond_dim),
            diffusion_step_embed_dim: 256,
            down_dims: vec![256, 512, 1024],
            kernel_size: 5,
            n_groups: 8,
            cond_predict_scale: true,
        }
    }

    /// Checks that the network can be built and keeps lengths consistent.
    pub fn validate(&self) -> Result<(), NnError> {
        let err = |key: &'static str, message: String| Err(NnError::Config { key, message });
        if self.input_dim < 1 {
            return err(
                "input_dim",
                format!("{} must be at least 1", self.input_dim),
            );
        }
        if let Some(g) = self.global_cond_dim {
            if g < 1 {
                return err("global_cond_dim", format!("{g} must be at least 1"));
            }
        }
        let d = self.diffusion_step_embed_dim;
        if d < 4 || d % 2 != 0 {
            return err(
                "diffusion_step_embed_dim",
                format!("{d} must be even and at least 4"),
            );
        }
        if self.down_dims.is_empty() {
            return err("down_dims", "needs at least one level".into());
        }
        if self.kernel_size < 1 || self.kernel_size % 2 == 0 {
            return err(
                "kernel_size",
                format!(
                    "{} must be odd (padding k//2 keeps the length only for odd kernels)",
                    self.kernel_size
                ),
            );
        }
        if self.n_groups < 1 {
            return err("n_groups", format!("{} must be at least 1", self.n_groups));
        }
        for &c in &self.down_dims {
            if c < 1 || c % self.n_groups != 0 {
                return err(
                    "down_dims",
                    format!(
                        "{c} must be a positive multiple of n_groups = {} (GroupNorm)",
                        self.n_groups
                    ),
                );
            }
        }
        if self.down_dims[0] % 8 != 0 {
            return err(
                "down_dims",
                format!(
                    "the first level ({}) must be a multiple of 8: DP's final Conv1dBlock uses GroupNorm(8)",
                    self.down_dims[0]
                ),
            );
        }
        Ok(())
    }

    /// Size of the FiLM condition: embedding plus global condition.
    pub fn cond_dim(&self) -> i64 {
        self.diffusion_step_embed_dim + self.global_cond_dim.unwrap_or(0)
    }

    /// The horizon must be a multiple of this (`2^(levels−1)`).
    pub fn horizon_multiple(&self) -> i64 {
        1 << (self.down_dims.len() - 1)
    }
}

/// One down level: two residual blocks, then a downsample except at the last level.
#[derive(Debug)]
struct DownLevel {
    res: [ConditionalResidualBlock1D; 2],
    down: Option<Downsample1d>,
}

/// One up level: two residual blocks on `[x, skip]`, then an upsample.
#[derive(Debug)]
struct UpLevel {
    res: [ConditionalResidualBlock1D; 2],
    up: Option<Upsample1d>,
}

/// DP's `ConditionalUnet1D`: a 1-D U-Net over the action sequence, FiLM-conditioned
/// on `[timestep embedding, global_cond]`. Parameter names equal DP's
/// `state_dict` keys (without the policy's `model.` prefix).
#[derive(Debug)]
pub struct ConditionalUnet1D {
    config: UnetConfig,
    pos_emb: SinusoidalPosEmb,
    step_lin1: nn::Linear,
    step_lin2: nn::Linear,
    down: Vec<DownLevel>,
    mid: [ConditionalResidualBlock1D; 2],
    up: Vec<UpLevel>,
    final_block: Conv1dBlock,
    final_conv: nn::Conv1D,
    device: Device,
}

impl ConditionalUnet1D {
    /// Builds the network under `vs` (usually `var_store.root()`), with
    /// PyTorch's default initialisation drawn from torch's global RNG
    /// (seed it with `tch::manual_seed` for determinism).
    pub fn new(vs: &nn::Path, config: &UnetConfig) -> Result<Self, NnError> {
        config.validate()?;
        let c = config;
        let dsed = c.diffusion_step_embed_dim;
        let cond_dim = c.cond_dim();
        let (k, g, s) = (c.kernel_size, c.n_groups, c.cond_predict_scale);
        let enc = vs / "diffusion_step_encoder";
        let step_lin1 = linear(&(&enc / 1), dsed, dsed * 4);
        let step_lin2 = linear(&(&enc / 3), dsed * 4, dsed);

        let mut all_dims = vec![c.input_dim];
        all_dims.extend(&c.down_dims);
        let in_out: Vec<(i64, i64)> = all_dims.windows(2).map(|w| (w[0], w[1])).collect();
        let res = |p: nn::Path, i: i64, o: i64| {
            ConditionalResidualBlock1D::new(&p, i, o, cond_dim, k, g, s)
        };

        let mid_dim = *all_dims.last().expect("validated: at least one level");
        let mid_p = vs / "mid_modules";
        let mid = [
            res(&mid_p / 0, mid_dim, mid_dim),
            res(&mid_p / 1, mid_dim, mid_dim),
        ];

        let down_p = vs / "down_modules";
        let n = in_out.len();
        let down = in_out
            .iter()
            .enumerate()
            .map(|(i, &(di, dout))| {
                let p = &down_p / i;
                DownLevel {
                    res: [res(&p / 0, di, dout), res(&p / 1, dout, dout)],
                    down: (i + 1 < n).then(|| Downsample1d::new(&(&p / 2), dout)),
                }
            })
            .collect();

        // DP: `for ind, (dim_in, dim_out) in enumerate(reversed(in_out[1:]))` with
        // `is_last = ind >= len(in_out) - 1`, which never holds: every up level upsamples.
        let up_p = vs / "up_modules";
        let up = in_out[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(i, &(di, dout))| {
                let p = &up_p / i;
                let is_last = i + 1 >= n;
                UpLevel {
                    res: [res(&p / 0, dout * 2, di), res(&p / 1, di, di)],
                    up: (!is_last).then(|| Upsample1d::new(&(&p / 2), di)),
                }
            })
            .collect();

        let start_dim = c.down_dims[0];
        let fc = vs / "final_conv";
        // DP builds this block without n_groups, so it has GroupNorm(8).
        let final_block = Conv1dBlock::new(&(&fc / 0), start_dim, start_dim, k, 8);
        let final_conv = conv1d(&(&fc / 1), start_dim, c.input_dim, 1, 1, 0);
        Ok(ConditionalUnet1D {
            config: c.clone(),
            pos_emb: SinusoidalPosEmb::new(dsed),
            step_lin1,
            step_lin2,
            down,
            mid,
            up,
            final_block,
            final_conv,
            device: vs.device(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &UnetConfig {
        &self.config
    }

    /// Checks the inputs of [`ConditionalUnet1D::forward`].
    pub fn check_inputs(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        global_cond: Option<&Tensor>,
    ) -> Result<(), NnError> {
        self.check_sample(sample)?;
        let c = &self.config;
        let s = sample.size();
        let ts = timesteps.size();
        if !(ts.is_empty() || ts == [1] || ts == [s[0]]) {
            return shape_err(
                "timesteps",
                format!("[{}] (one per sample), [1] or a scalar", s[0]),
                format!("{ts:?}"),
            );
        }
        match (c.global_cond_dim, global_cond) {
            (Some(g), Some(gc)) => {
                if gc.size() != [s[0], g] {
                    return shape_err(
                        "global_cond",
                        format!("[{}, {g}]", s[0]),
                        format!("{:?}", gc.size()),
                    );
                }
                if gc.kind() != Kind::Float {
                    return shape_err("global_cond", "float32".into(), format!("{:?}", gc.kind()));
                }
                if gc.device() != self.device {
                    return shape_err(
                        "global_cond",
                        format!("on {:?}", self.device),
                        format!("on {:?}", gc.device()),
                    );
                }
            }
            (Some(g), None) => {
                return shape_err("global_cond", format!("[{}, {g}]", s[0]), "none".into())
            }
            (None, Some(gc)) => {
                return shape_err(
                    "global_cond",
                    "none (global_cond_dim is not set)".into(),
                    format!("{:?}", gc.size()),
                )
            }
            (None, None) => {}
        }
        if timesteps.device() != self.device {
            return shape_err(
                "timesteps",
                format!("on {:?}", self.device),
                format!("on {:?}", timesteps.device()),
            );
        }
        Ok(())
    }

    /// Checks a `sample` `[B, horizon, input_dim]`: shape, horizon multiple, dtype, device.
    fn check_sample(&self, sample: &Tensor) -> Result<(), NnError> {
        let c = &self.config;
        let s = sample.size();
        if s.len() != 3 || s[2] != c.input_dim || s[0] < 1 {
            return shape_err(
                "sample",
                format!("[B, horizon, {}]", c.input_dim),
                format!("{s:?}"),
            );
        }
        let m = c.horizon_multiple();
        if s[1] < 1 || s[1] % m != 0 {
            return shape_err(
                "sample",
                format!(
                    "a horizon that is a positive multiple of {m} ({} U-Net levels)",
                    c.down_dims.len()
                ),
                format!("horizon {}", s[1]),
            );
        }
        if sample.kind() != Kind::Float {
            return shape_err("sample", "float32".into(), format!("{:?}", sample.kind()));
        }
        if sample.device() != self.device {
            return shape_err(
                "sample",
                format!("on {:?}", self.device),
                format!("on {:?}", sample.device()),
            );
        }
        Ok(())
    }

    /// `sample` `[B, T, input_dim]`, `timesteps` `[B]` (or a scalar / `[1]`,
    /// broadcast), `global_cond` `[B, global_cond_dim]` → `[B, T, input_dim]`.
    pub fn forward(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        global_cond: Option<&Tensor>,
    ) -> Result<Tensor, NnError> {
        self.check_inputs(sample, timesteps, global_cond)?;
        let b = sample.size()[0];
        let t = timesteps.reshape([-1]).expand([b], false);
        let cond = self.condition(&t, global_cond);
        let films: Vec<Film> = self.blocks().map(|r| r.film(&cond)).collect();
        Ok(self.run(sample, &films))
    }

    /// The FiLM input `[timestep embedding, global_cond]` for timesteps `[n]`
    /// and `global_cond` `[n, G]`.
    fn condition(&self, t: &Tensor, global_cond: Option<&Tensor>) -> Tensor {
        let emb = self.pos_emb.forward(t);
        let cond = self.step_lin2.forward(&self.step_lin1.forward(&emb).mish());
        match global_cond {
            Some(gc) => Tensor::cat(&[cond, gc.shallow_clone()], -1),
            None => cond,
        }
    }

    /// The residual blocks, in the order [`Self::run`] applies them.
    fn blocks(&self) -> impl Iterator<Item = &ConditionalResidualBlock1D> {
        let down = self.down.iter().flat_map(|l| l.res.iter());
        let up = self.up.iter().flat_map(|l| l.res.iter());
        down.chain(self.mid.iter()).chain(up)
    }

    /// The U-Net on `sample` `[B, T, input_dim]` with one FiLM term per block.
    fn run(&self, sample: &Tensor, films: &[Film]) -> Tensor {
        let mut films = films.iter();
        let mut film = || films.next().expect("one FiLM term per residual block");
        let mut x = sample.transpose(1, 2);
        let mut h = Vec::with_capacity(self.down.len());
        for level in &self.down {
            x = level.res[0].forward_film(&x, film());
            x = level.res[1].forward_film(&x, film());
            h.push(x.shallow_clone());
            if let Some(d) = &level.down {
                x = d.forward(&x);
            }
        }
        for m in &self.mid {
            x = m.forward_film(&x, film());
        }
        for level in &self.up {
            let skip = h.pop().expect("one skip per up level");
            x = Tensor::cat(&[x, skip], 1);
            x = level.res[0].forward_film(&x, film());
            x = level.res[1].forward_film(&x, film());
            if let Some(u) = &level.up {
                x = u.forward(&x);
            }
        }
        let x = self.final_conv.forward(&self.final_block.forward(&x));
        x.transpose(1, 2)
    }

    /// Bytes a [`UnetPlan`] of `steps` steps at batch `batch` holds.
    pub fn plan_bytes(&self, steps: usize, batch: i64) -> u64 {
        let width: i64 = self.blocks().map(|r| r.film_width()).sum();
        (steps as u64) * (batch.max(0) as u64) * (width as u64) * 4
    }

    /// The FiLM terms of every block at each of `timesteps` under
    /// `global_cond` `[B, global_cond_dim]` (none without global
    /// conditioning), for [`Self::forward_planned`]: the timestep embedding and
    /// one projection per block for all steps at once, instead of per step.
    pub fn plan(
        &self,
        timesteps: &[i64],
        global_cond: Option<&Tensor>,
        batch: i64,
    ) -> Result<UnetPlan, NnError> {
        let probe = Tensor::zeros(
            [batch, self.config.horizon_multiple(), self.config.input_dim],
            (Kind::Float, self.device),
        );
        let t0 = Tensor::from(0i64).to_device(self.device);
        self.check_inputs(&probe, &t0, global_cond)?;
        let n = timesteps.len() as i64;
        let t = Tensor::from_slice(timesteps)
            .to_device(self.device)
            .repeat_interleave_self_int(batch, 0, None);
        let gc = global_cond.map(|g| g.repeat([n, 1]));
        let cond = self.condition(&t, gc.as_ref());
        let all: Vec<Film> = self.blocks().map(|r| r.film(&cond)).collect();
        let steps = (0..n)
            .map(|i| all.iter().map(|f| f.rows(i * batch, batch)).collect())
            .collect();
        Ok(UnetPlan { batch, steps })
    }

    /// [`Self::forward`] at step `step` of `plan`: the same output for the
    /// plan's timestep and condition.
    pub fn forward_planned(
        &self,
        sample: &Tensor,
        plan: &UnetPlan,
        step: usize,
    ) -> Result<Tensor, NnError> {
        self.check_sample(sample)?;
        let b = sample.size()[0];
        let films = plan.steps.get(step).filter(|_| b == plan.batch);
        let Some(films) = films else {
            return Err(NnError::Shape {
                tensor: "sample".into(),
                expected: format!(
                    "batch {} at a step below {} (as planned)",
                    plan.batch,
                    plan.steps.len()
                ),
                found: format!("batch {b} at step {step}"),
            });
        };
        Ok(self.run(sample, films))
    }
}

/// The FiLM terms of a reverse process, per step and residual block
/// ([`ConditionalUnet1D::plan`]).
#[derive(Debug)]
pub struct UnetPlan {
    batch: i64,
    steps: Vec<Vec<Film>>,
}
