//! A small MLP `Denoiser` shipped as a dynamic VADF plugin.
//!
//! The network sees the flattened noisy chunk, a sinusoidal embedding of the
//! timestep and the flattened observation window, and predicts the noise (or
//! the clean chunk) for the whole chunk at once.
use std::sync::Mutex;

use serde::Deserialize;
use vadf_api::tch::{nn, nn::Module, Kind, Tensor};
use vadf_api::{
    BuildContext, Constructor, Denoiser, ObsBatch, PluginEntry, PolicyDims, Registrar, Result,
    VadfError,
};

/// Parameters of `[backbone] kind = "mlp-denoiser"`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpParams {
    /// Width of the hidden layers.
    #[serde(default = "default_hidden")]
    pub hidden: i64,
    /// Number of hidden layers.
    #[serde(default = "default_layers")]
    pub layers: i64,
    /// Size of the timestep embedding.
    #[serde(default = "default_time_dim")]
    pub time_embed_dim: i64,
}

fn default_hidden() -> i64 {
    256
}
fn default_layers() -> i64 {
    2
}
fn default_time_dim() -> i64 {
    32
}

/// The MLP denoiser.
pub struct MlpDenoiser {
    vs: nn::VarStore,
    net: nn::Sequential,
    dims: PolicyDims,
    time_embed_dim: i64,
}

/// Held while torch's global generator is seeded and the layers drawn, so
/// two denoisers built at once still get the weights of their own seed.
static SEEDED_INIT: Mutex<()> = Mutex::new(());

impl MlpDenoiser {
    /// Builds the layers with torch's default initialisation drawn after
    /// `manual_seed(ctx.seed)`: the same context gives the same weights.
    fn new(ctx: &BuildContext, p: &MlpParams) -> Self {
        let d = &ctx.policy;
        let _seeded = SEEDED_INIT.lock().unwrap_or_else(|e| e.into_inner());
        vadf_api::tch::manual_seed(ctx.seed as i64);
        let vs = nn::VarStore::new(ctx.device);
        let root = vs.root();
        let input =
            (d.horizon * d.action_dim + d.n_obs_steps * d.state_dim) as i64 + p.time_embed_dim;
        let mut net = nn::seq();
        let mut width = input;
        for i in 0..p.layers {
            net = net
                .add(nn::linear(
                    &root / format!("layer{i}"),
                    width,
                    p.hidden,
                    Default::default(),
                ))
                .add_fn(|x| x.mish());
            width = p.hidden;
        }
        net = net.add(nn::linear(
            &root / "out",
            width,
            (d.horizon * d.action_dim) as i64,
            Default::default(),
        ));
        MlpDenoiser {
            vs,
            net,
            dims: d.clone(),
            time_embed_dim: p.time_embed_dim,
        }
    }

    fn time_embedding(&self, t: &Tensor) -> Tensor {
        let half = self.time_embed_dim / 2;
        let scale = (10000f64).ln() / (half - 1).max(1) as f64;
        let freqs = (Tensor::arange(half, (Kind::Float, t.device())) * -scale).exp();
        let args = t.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
        Tensor::cat(&[args.sin(), args.cos()], 1)
    }
}

impl Denoiser for MlpDenoiser {
    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }

    fn encode(&self, obs: &ObsBatch, _train: bool) -> Result<Tensor> {
        let want = [self.dims.n_obs_steps as i64, self.dims.state_dim as i64];
        let size = obs.state.size();
        if size.len() != 3 || size[1..] != want {
            return Err(VadfError::shape(
                "obs.state",
                format!("[B, {}, {}]", want[0], want[1]),
                format!("{size:?}"),
            ));
        }
        Ok(obs.state.flatten(1, -1))
    }

    fn predict(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        _train: bool,
    ) -> Result<Tensor> {
        let (h, a) = (self.dims.horizon as i64, self.dims.action_dim as i64);
        let size = sample.size();
        if size.len() != 3 || size[1..] != [h, a] {
            return Err(VadfError::shape(
                "sample",
                format!("[B, {h}, {a}]"),
                format!("{size:?}"),
            ));
        }
        let b = size[0];
        if timesteps.size() != [b] {
            return Err(VadfError::shape(
                "timesteps",
                format!("[{b}] (one per sample)"),
                format!("{:?}", timesteps.size()),
            ));
        }
        let c = (self.dims.n_obs_steps * self.dims.state_dim) as i64;
        if cond.size() != [b, c] {
            return Err(VadfError::shape(
                "cond",
                format!("[{b}, {c}] (what `encode` returns)"),
                format!("{:?}", cond.size()),
            ));
        }
        let x = Tensor::cat(
            &[
                sample.flatten(1, -1),
                self.time_embedding(timesteps),
                cond.shallow_clone(),
            ],
            1,
        );
        Ok(self.net.forward(&x).view([-1, h, a]))
    }
}

fn validate(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    let p: MlpParams = ctx.parse(table)?;
    ctx.check_range("hidden", p.hidden, 1, 1 << 16)?;
    ctx.check_range("layers", p.layers, 1, 64)?;
    ctx.check_range("time_embed_dim", p.time_embed_dim, 2, 4096)
}

// No panic handling here: the registrar runs this factory, and every method
// of the denoiser it returns, under a guard compiled into this library.
fn build(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Box<dyn Denoiser>> {
    validate(ctx, table)?;
    let p: MlpParams = ctx.parse(table)?;
    Ok(Box::new(MlpDenoiser::new(ctx, &p)))
}

/// Adds the plugin (the host calls it through `export_plugin!`).
fn register(r: &mut Registrar) {
    r.add(PluginEntry {
        name: "mlp-denoiser",
        description: "small MLP noise predictor (example dynamic plugin)",
        validate,
        build: Constructor::Denoiser(build),
    });
}

vadf_api::export_plugin!("mlp-denoiser", register);

#[cfg(test)]
mod tests;
