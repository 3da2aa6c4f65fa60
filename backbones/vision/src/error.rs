//! The crate's error enum.

/// What can go wrong configuring or running an image encoder.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    /// A configuration value is unusable.
    #[error("invalid image encoder config `{key}`: {message}")]
    Config {
        /// The parameter.
        key: &'static str,
        /// What was wrong and what is valid.
        message: String,
    },
    /// An input tensor has the wrong shape or kind.
    #[error("shape mismatch for {tensor}: expected {expected}, found {found}")]
    Shape {
        /// Which tensor.
        tensor: &'static str,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

impl From<VisionError> for vadf_api::VadfError {
    fn from(e: VisionError) -> Self {
        match e {
            VisionError::Shape {
                tensor,
                expected,
                found,
            } => vadf_api::VadfError::shape(tensor, expected, found),
            other => vadf_api::VadfError::plugin("vadf-vision", other),
        }
    }
}
