//! What can go wrong between ranks.

/// An error of the distributed layer.
#[derive(Debug, thiserror::Error)]
pub enum DistError {
    /// A launcher variable is missing or malformed.
    #[error("environment variable {var}={value:?}: {why} (torchrun sets RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT)")]
    Env {
        /// The variable.
        var: &'static str,
        /// What it held (empty when unset).
        value: String,
        /// What is wrong with it.
        why: String,
    },
    /// The ranks did not meet (store or process group creation failed).
    #[error(
        "rank {rank} of {world} could not join the group at {addr} within {timeout_ms} ms: {cause}"
    )]
    Rendezvous {
        /// This process's rank.
        rank: usize,
        /// The group's size.
        world: usize,
        /// `MASTER_ADDR:MASTER_PORT`.
        addr: String,
        /// The timeout it waited.
        timeout_ms: u64,
        /// c10d's message.
        cause: String,
    },
    /// A collective failed (a peer died, timed out, or refused the tensors).
    #[error("{op} on rank {rank} of {world} failed: {cause}")]
    Collective {
        /// The collective.
        op: &'static str,
        /// This process's rank.
        rank: usize,
        /// The group's size.
        world: usize,
        /// c10d's message.
        cause: String,
    },
    /// The tensors given cannot take part in the collective.
    #[error("{op}: {why}")]
    BadTensors {
        /// The collective.
        op: &'static str,
        /// What is wrong.
        why: String,
    },
}
