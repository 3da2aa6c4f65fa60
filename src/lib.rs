//! The VADF runtime: config composition, dynamic plugin loading, training,
//! rollouts and reports. The `vadf` binary is a thin CLI over this library.
#![warn(missing_docs)]

pub mod checkpoint;
pub mod ema;
mod plugins_linked;
pub mod trainer;
