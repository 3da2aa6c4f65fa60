//! Panic guards for dynamic plugins. A panic must not unwind from a plugin
//! library into the host (each has its own Rust runtime; the host would
//! abort), so plugin code catches panics itself and returns errors. These
//! helpers are generic, so they are compiled into the plugin and use its runtime.
use std::panic::{catch_unwind, AssertUnwindSafe};

use tch::{nn::VarStore, Tensor};

use crate::{Denoiser, ObsBatch, Result, VadfError};

/// Runs `f`, turning a panic into [`VadfError::Panicked`] named `plugin`.
pub fn guarded<T>(plugin: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| {
        Err(VadfError::Panicked {
            plugin: plugin.to_string(),
            message: crate::error::panic_message(&*p),
        })
    })
}

/// A [`Denoiser`] whose every call runs under [`guarded`].
pub struct GuardedDenoiser<D> {
    name: &'static str,
    inner: D,
}

impl<D: Denoiser> GuardedDenoiser<D> {
    /// Wraps a denoiser; `name` appears in panic errors.
    pub fn new(name: &'static str, inner: D) -> Self {
        GuardedDenoiser { name, inner }
    }
}

impl<D: Denoiser> Denoiser for GuardedDenoiser<D> {
    fn var_store(&self) -> &VarStore {
        self.inner.var_store()
    }

    fn var_store_mut(&mut self) -> &mut VarStore {
        self.inner.var_store_mut()
    }

    fn encode(&self, obs: &ObsBatch, train: bool) -> Result<Tensor> {
        guarded(self.name, || self.inner.encode(obs, train))
    }

    fn predict(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        guarded(self.name, || {
            self.inner.predict(sample, timesteps, cond, train)
        })
    }
}
