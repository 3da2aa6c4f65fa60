//! The crate's error enum.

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
    /// A weight file lacks a tensor the network has.
    #[error("weights lack `{name}` ({expected:?}); the file has {available} tensors{hint}")]
    MissingTensor {
        /// The network's parameter name.
        name: String,
        /// Its shape in the network.
        expected: Vec<i64>,
        /// How many tensors the file has.
        available: usize,
        /// A hint, e.g. a prefix to strip.
        hint: String,
    },
    /// A weight file's tensor has another shape than the network's parameter.
    #[error(
        "weight `{name}` has shape {found:?} in the file but {expected:?} in the network; \
         the checkpoint was made with another config"
    )]
    WeightShape {
        /// The parameter name.
        name: String,
        /// The network's shape.
        expected: Vec<i64>,
        /// The file's shape.
        found: Vec<i64>,
    },
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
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
