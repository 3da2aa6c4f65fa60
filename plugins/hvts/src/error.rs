//! The crate's error enum.

/// Errors of the HVTS crate.
#[derive(Debug, thiserror::Error)]
pub enum HvtsError {
    /// The input given to an oracle or the tracker is unusable.
    #[error("{0}")]
    Input(String),
    /// A VLM reply could not be used, even after repair.
    #[error("unusable VLM reply: {0}")]
    Reply(String),
    /// A schedule table file is wrong.
    #[error("schedule table {path}: {message}")]
    Table {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong and how to fix it.
        message: String,
    },
    /// The background oracle runtime could not start.
    #[error("cannot start the oracle runtime: {0}")]
    Runtime(String),
}

impl From<HvtsError> for vadf_api::VadfError {
    fn from(e: HvtsError) -> Self {
        vadf_api::VadfError::plugin("vadf-hvts", e)
    }
}
