//! # vadf-dist
//!
//! torch.distributed's own engine for tch: a c10d `TCPStore` rendezvous and
//! a `ProcessGroupGloo` (CPU tensors) from the libtorch tch links, through a
//! small C++ shim (`shim/c10d_shim.cpp`). No collective is written here: the
//! all-reduce, broadcast, barrier and all-gather are c10d's.
//!
//! Ranks meet the way torchrun launches them: [`Rendezvous::from_env`] reads
//! `RANK`, `WORLD_SIZE`, `MASTER_ADDR`, `MASTER_PORT` (and `LOCAL_RANK`,
//! `GLOO_SOCKET_IFNAME` as PyTorch does). Every call takes a timeout; a rank
//! that dies makes the others' next collective fail with a [`DistError`]
//! naming the rank and c10d's message, never a hang past the timeout.
#![warn(missing_docs)]

mod error;
mod ffi;
mod group;
mod rendezvous;

pub use error::DistError;
pub use group::{ProcessGroup, ReduceOp, DEFAULT_BUCKET_BYTES};
pub use rendezvous::{free_loopback_port, Rendezvous};

/// This crate's result.
pub type Result<T> = std::result::Result<T, DistError>;
