//! # vadf-torchscript
//!
//! Any TorchScript ε- (or x₀-) network exported from PyTorch becomes a VADF
//! [`Denoiser`], registered as the denoiser plugin `torchscript`.
//!
//! The network's `forward` must be
//! `(noisy [B, horizon, action_dim] float, timestep [B] int64, cond [B, C] float) -> [B, horizon, action_dim]`.
//! The condition is, by default, the normalised observation window flattened:
//! `cond = obs.state.reshape(B, n_obs_steps * state_dim)` (step-major: all of
//! step 0, then step 1...), i.e. DP's `global_cond` for low-dim policies. With
//! `obs_encoder`, a second TorchScript module maps `obs.state [B, n_obs_steps, state_dim]`
//! to `cond [B, C]` instead, and is trained along with the network.
//!
//! Both modules are loaded with [`TrainableCModule::load`], so their
//! parameters live in the denoiser's [`VarStore`] (under `net.` and
//! `obs_encoder.`, dots in TorchScript names replaced by `_`) and share storage
//! with the modules: optimisers, EMA and checkpoint loading act on the very
//! tensors the modules compute with.
#![warn(missing_docs)]

use std::cell::{Cell, RefCell};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device, Kind, Tensor, TrainableCModule};
use vadf_api::{BuildContext, Denoiser, ObsBatch, PolicyDims, VadfError};

/// The plugin name users write as `kind = "torchscript"`.
pub const PLUGIN_NAME: &str = "torchscript";

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum TorchScriptError {
    /// The file does not exist.
    #[error("{}: TorchScript file not found ({what})", .path.display())]
    NotFound {
        /// The resolved path.
        path: PathBuf,
        /// Which module (`network`, `obs encoder`).
        what: String,
    },
    /// The file exists but libtorch cannot load it as TorchScript.
    #[error(
        "{}: not a TorchScript module ({what}); export it with \
         `torch.jit.script(model).save(path)` or `torch.jit.trace(...)`: {source}",
        .path.display()
    )]
    NotTorchScript {
        /// The resolved path.
        path: PathBuf,
        /// Which module.
        what: String,
        /// libtorch's message.
        #[source]
        source: tch::TchError,
    },
    /// Running a module failed (wrong arity, dtype or inner shape).
    #[error(
        "{what} failed on inputs {inputs}: {source}; the network must accept \
         (noisy [B, horizon, action_dim] float, timestep [B] int64, cond [B, C] float)"
    )]
    Forward {
        /// Which module.
        what: String,
        /// Shapes given.
        inputs: String,
        /// libtorch's message.
        #[source]
        source: tch::TchError,
    },
    /// A tensor has the wrong shape.
    #[error("{tensor}: expected {expected}, found {found}")]
    Shape {
        /// Which tensor.
        tensor: String,
        /// Expected shape.
        expected: String,
        /// Found shape.
        found: String,
    },
}

impl From<TorchScriptError> for VadfError {
    fn from(e: TorchScriptError) -> Self {
        VadfError::plugin("vadf-torchscript", e)
    }
}

/// The `torchscript` plugin's TOML table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorchScriptParams {
    /// The ε-network file (`torch.jit.save` output), relative to the config file.
    pub path: String,
    /// Optional observation encoder file: `[B, n_obs_steps, state_dim] -> [B, C]`.
    #[serde(default)]
    pub obs_encoder: Option<String>,
}

/// A TorchScript network (and optional obs encoder) as a [`Denoiser`].
#[derive(Debug)]
pub struct TorchScriptDenoiser {
    vs: VarStore,
    net: RefCell<TrainableCModule>,
    encoder: Option<RefCell<TrainableCModule>>,
    /// Mode last set on the modules (`None` before the first call).
    mode: Cell<Option<bool>>,
    dims: PolicyDims,
    cond_dim: i64,
}

fn load_module(
    path: &Path,
    what: &str,
    vs_path: tch::nn::Path,
) -> Result<TrainableCModule, TorchScriptError> {
    if !path.is_file() {
        return Err(TorchScriptError::NotFound {
            path: path.to_path_buf(),
            what: what.into(),
        });
    }
    TrainableCModule::load(path, vs_path).map_err(|source| TorchScriptError::NotTorchScript {
        path: path.to_path_buf(),
        what: what.into(),
        source,
    })
}

fn shapes(ts: &[&Tensor]) -> String {
    ts.iter()
        .map(|t| format!("{:?} {:?}", t.size(), t.kind()))
        .collect::<Vec<_>>()
        .join(", ")
}

impl TorchScriptDenoiser {
    /// Loads `net` (and `obs_encoder`) on `device` for `dims`, then runs one
    /// dry forward pass (batch 1, zeros) to check that the modules take the
    /// documented inputs and return `[1, horizon, action_dim]`.
    pub fn load(
        net: impl AsRef<Path>,
        obs_encoder: Option<&Path>,
        dims: &PolicyDims,
        device: Device,
    ) -> Result<Self, TorchScriptError> {
        let vs = VarStore::new(device);
        let net = load_module(net.as_ref(), "network", vs.root() / "net")?;
        let encoder = obs_encoder
            .map(|p| load_module(p, "obs encoder", vs.root() / "obs_encoder"))
            .transpose()?;
        let mut d = TorchScriptDenoiser {
            vs,
            net: RefCell::new(net),
            encoder: encoder.map(RefCell::new),
            mode: Cell::new(None),
            dims: dims.clone(),
            cond_dim: (dims.n_obs_steps * dims.state_dim) as i64,
        };
        let obs = ObsBatch {
            state: Tensor::zeros(
                [1, dims.n_obs_steps as i64, dims.state_dim as i64],
                (Kind::Float, device),
            ),
            image: None,
            points: None,
        };
        let cond_dim = tch::no_grad(|| -> Result<i64, TorchScriptError> {
            let cond = d.encode_inner(&obs, false)?;
            d.cond_dim = cond.size()[1];
            let sample = Tensor::zeros(
                [1, dims.horizon as i64, dims.action_dim as i64],
                (Kind::Float, device),
            );
            let t = Tensor::zeros([1], (Kind::Int64, device));
            let _ = d.predict_inner(&sample, &t, &cond, false)?;
            Ok(d.cond_dim)
        })?;
        d.cond_dim = cond_dim;
        Ok(d)
    }

    /// Builds from the plugin's table; paths are relative to the config file.
    pub fn from_params(ctx: &BuildContext, p: &TorchScriptParams) -> vadf_api::Result<Self> {
        let enc = p.obs_encoder.as_ref().map(|e| ctx.resolve_path(e));
        Ok(TorchScriptDenoiser::load(
            ctx.resolve_path(&p.path),
            enc.as_deref(),
            &ctx.policy,
            ctx.device,
        )?)
    }

    /// Width C of the condition `encode` returns.
    pub fn cond_dim(&self) -> i64 {
        self.cond_dim
    }

    fn set_mode(&self, train: bool) {
        if self.mode.get() == Some(train) {
            return;
        }
        let apply = |m: &RefCell<TrainableCModule>| {
            let mut m = m.borrow_mut();
            if train {
                m.set_train()
            } else {
                m.set_eval()
            }
        };
        apply(&self.net);
        if let Some(e) = &self.encoder {
            apply(e);
        }
        self.mode.set(Some(train));
    }

    fn encode_inner(&self, obs: &ObsBatch, train: bool) -> Result<Tensor, TorchScriptError> {
        let (to, d) = (self.dims.n_obs_steps as i64, self.dims.state_dim as i64);
        let s = obs.state.size();
        if s.len() != 3 || s[1] < to || s[2] != d {
            return Err(TorchScriptError::Shape {
                tensor: "obs.state".into(),
                expected: format!("[B, >= {to}, {d}] (batch, obs steps, state_dim)"),
                found: format!("{s:?}"),
            });
        }
        let state = obs
            .state
            .narrow(1, 0, to)
            .to_kind(Kind::Float)
            .to_device(self.vs.device());
        let b = s[0];
        match &self.encoder {
            None => Ok(state.reshape([b, to * d])),
            Some(enc) => {
                self.set_mode(train);
                let c = enc.borrow().forward_ts(&[&state]).map_err(|source| {
                    TorchScriptError::Forward {
                        what: "obs encoder".into(),
                        inputs: shapes(&[&state]),
                        source,
                    }
                })?;
                let cs = c.size();
                if cs.len() != 2 || cs[0] != b {
                    return Err(TorchScriptError::Shape {
                        tensor: "obs encoder output".into(),
                        expected: format!("[{b}, C]"),
                        found: format!("{cs:?}"),
                    });
                }
                Ok(c)
            }
        }
    }

    fn predict_inner(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> Result<Tensor, TorchScriptError> {
        let (h, a) = (self.dims.horizon as i64, self.dims.action_dim as i64);
        let s = sample.size();
        if s.len() != 3 || s[1] != h || s[2] != a {
            return Err(TorchScriptError::Shape {
                tensor: "sample".into(),
                expected: format!("[B, {h}, {a}] (batch, horizon, action_dim)"),
                found: format!("{s:?}"),
            });
        }
        let b = s[0];
        if timesteps.size() != [b] {
            return Err(TorchScriptError::Shape {
                tensor: "timesteps".into(),
                expected: format!("[{b}] int64"),
                found: format!("{:?}", timesteps.size()),
            });
        }
        if cond.size() != [b, self.cond_dim] {
            return Err(TorchScriptError::Shape {
                tensor: "cond".into(),
                expected: format!("[{b}, {}], as encode returns", self.cond_dim),
                found: format!("{:?}", cond.size()),
            });
        }
        let t = timesteps.to_kind(Kind::Int64);
        self.set_mode(train);
        let y = self
            .net
            .borrow()
            .forward_ts(&[sample, &t, cond])
            .map_err(|source| TorchScriptError::Forward {
                what: "network".into(),
                inputs: shapes(&[sample, &t, cond]),
                source,
            })?;
        if y.size() != s {
            return Err(TorchScriptError::Shape {
                tensor: "network output".into(),
                expected: format!("{s:?} (shaped like the noisy sample)"),
                found: format!("{:?}", y.size()),
            });
        }
        Ok(y)
    }
}

impl Denoiser for TorchScriptDenoiser {
    fn var_store(&self) -> &VarStore {
        &self.vs
    }

    fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    /// The flattened normalised window `[B, n_obs_steps * state_dim]`, or the
    /// obs encoder's output.
    fn encode(&self, obs: &ObsBatch, train: bool) -> vadf_api::Result<Tensor> {
        Ok(self.encode_inner(obs, train)?)
    }

    fn predict(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> vadf_api::Result<Tensor> {
        Ok(self.predict_inner(sample, timesteps, cond, train)?)
    }
}

fn parse_checked(
    ctx: &BuildContext,
    table: &vadf_api::toml::Table,
) -> vadf_api::Result<TorchScriptParams> {
    let p: TorchScriptParams = ctx.parse(table)?;
    let files = [
        ("path", Some(&p.path)),
        ("obs_encoder", p.obs_encoder.as_ref()),
    ];
    for (key, f) in files {
        if let Some(f) = f {
            ctx.existing_file(key, f)?;
        }
    }
    Ok(p)
}

fn validate(ctx: &BuildContext, table: &vadf_api::toml::Table) -> vadf_api::Result<()> {
    parse_checked(ctx, table).map(|_| ())
}

fn build(ctx: &BuildContext, table: &vadf_api::toml::Table) -> vadf_api::Result<Box<dyn Denoiser>> {
    let p = parse_checked(ctx, table)?;
    Ok(Box::new(TorchScriptDenoiser::from_params(ctx, &p)?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: PLUGIN_NAME,
        description: "any TorchScript noise-prediction network (noisy, timestep, cond) -> eps",
        validate,
        build: vadf_api::Constructor::Denoiser(build),
    }
}
