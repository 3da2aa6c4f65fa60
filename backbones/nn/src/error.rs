//! The crate's error enum.
use crate::LoadReport;

/// What can go wrong building, running or loading the shared layers.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// A network configuration value is unusable.
    #[error("invalid network config `{key}`: {message}")]
    Config {
        /// The parameter name.
        key: &'static str,
        /// What was wrong and what is valid.
        message: String,
    },
    /// An input tensor has the wrong shape, kind or device.
    #[error("shape mismatch for {tensor}: expected {expected}, found {found}")]
    Shape {
        /// Which tensor.
        tensor: String,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },
    /// Named tensors do not fit the network: the report names each one
    /// missing, unexpected, of another shape or of another dtype.
    #[error("cannot load weights: {0}")]
    Weights(Box<LoadReport>),
    /// Saved optimiser moments do not fit the optimiser's parameters.
    #[error("cannot restore the optimiser state (saved for another model?): {0}")]
    OptimizerState(Box<LoadReport>),
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

impl NnError {
    /// The error with the tensor names of a load report passed through `f`
    /// (e.g. back to the spelling of the file they came from).
    pub fn map_names(self, f: impl Fn(&str) -> String) -> Self {
        match self {
            NnError::Weights(r) => NnError::Weights(Box::new(r.renamed(f))),
            NnError::OptimizerState(r) => NnError::OptimizerState(Box::new(r.renamed(f))),
            other => other,
        }
    }
}

impl From<NnError> for vadf_api::VadfError {
    fn from(e: NnError) -> Self {
        match e {
            NnError::Shape {
                tensor,
                expected,
                found,
            } => vadf_api::VadfError::shape(tensor, expected, found),
            other => vadf_api::VadfError::plugin("vadf-nn", other),
        }
    }
}
