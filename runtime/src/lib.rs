//! # vadf-runtime
//!
//! The generic VADF runtime over the `vadf-api` traits: a run config composed
//! into plugins ([`config`], [`dynamic`] libraries the user [`allow`]ed), the trainer ([`trainer`], with
//! [`data`] windows and normalisers, [`ema`], [`checkpoint`]), inference
//! ([`policy`], [`rollout`]) and evaluation ([`eval`]). Observations become
//! tensors in one place, [`observation`]. It names no concrete plugin: what
//! is registered is whatever the application links in.
#![warn(missing_docs)]

pub mod allow;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod dynamic;
pub mod ema;
pub mod error;
pub mod eval;
pub mod observation;
pub mod overrides;
pub mod pipeline;
pub mod policy;
pub mod rng;
pub mod rollout;
pub mod tensorboard;
pub mod train;
pub mod trainer;
mod validate;

pub use allow::AllowList;
pub use config::{Composition, RunConfig};
pub use error::{error_chain, Result, RuntimeError};
pub use validate::NOT_CHECKED;
