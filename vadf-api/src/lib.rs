//! # vadf-api
//!
//! The traits, core types, error enum, plugin registry and dynamic-plugin ABI
//! of VADF (Vision-Adaptive Diffusion Policy Framework). Backbones, samplers,
//! oracles, schedulers, robots and datasets implement these traits in their
//! own crates and register a factory; the `vadf` runtime composes them from a
//! TOML config.
#![warn(missing_docs)]

pub mod abi;
pub mod atomic;
pub mod data;
pub mod error;
#[cfg(test)]
mod fingerprint;
pub mod guard;
pub mod lines;
pub mod registry;
pub mod rng;
#[cfg(any(test, feature = "testing"))]
pub mod testing;
pub mod text;
mod traits;
mod types;

pub use async_trait::async_trait;
pub use data::EpisodeBuffer;
pub use error::{Result, VadfError};
pub use inventory;
pub use registry::{
    BuildContext, Constructor, Origin, PluginEntry, PluginKind, Registrar, Registry,
};
pub use tch;
pub use toml;
pub use traits::*;
pub use types::*;
