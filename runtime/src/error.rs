//! The runtime's error enum. Errors of the plugins (and of `vadf-api`) pass
//! through unchanged as [`RuntimeError::Api`]; every runtime error converts
//! into [`VadfError`] with the same message for callers that speak the API's
//! error type.
use std::path::PathBuf;

use vadf_api::VadfError;

/// Result with [`RuntimeError`].
pub type Result<T, E = RuntimeError> = std::result::Result<T, E>;

/// What can go wrong in composing, training, checkpointing and rolling out.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A config value is wrong; names the file, the key path and what is valid.
    #[error("{file}: `{key}`: {message}")]
    Config {
        /// Config file the value came from.
        file: PathBuf,
        /// Dotted key path, e.g. `train.lr`.
        key: String,
        /// What was wrong and what would be valid.
        message: String,
    },
    /// A tensor, array or observation has the wrong shape.
    #[error("shape mismatch for {what}: expected {expected}, found {found}")]
    Shape {
        /// Which value.
        what: String,
        /// Expected shape, human-readable.
        expected: String,
        /// Found shape.
        found: String,
    },
    /// An observation cannot be turned into the policy's input.
    #[error("invalid observation: {0}")]
    Observation(String),
    /// A checkpoint cannot be resumed from by this run.
    #[error("cannot resume from {dir}: {message}")]
    Resume {
        /// The checkpoint directory.
        dir: PathBuf,
        /// What differs and how to fix it.
        message: String,
    },
    /// A value is not usable (NaN, out of range at run time, empty input...).
    #[error("invalid {what}: {message}")]
    Invalid {
        /// What was invalid.
        what: String,
        /// Why, and how to fix it.
        message: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// An error from a plugin or from `vadf-api`.
    #[error(transparent)]
    Api(#[from] VadfError),
    /// Ranks of a data-parallel run could not meet or lost one another.
    #[error(transparent)]
    Dist(#[from] vadf_dist::DistError),
}

impl RuntimeError {
    /// Shorthand for [`RuntimeError::Invalid`].
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        RuntimeError::Invalid {
            what: what.into(),
            message: message.into(),
        }
    }

    /// Shorthand for [`RuntimeError::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        RuntimeError::Io {
            path: path.into(),
            source,
        }
    }

    /// Shorthand for [`RuntimeError::Shape`].
    pub fn shape(
        what: impl Into<String>,
        expected: impl Into<String>,
        found: impl Into<String>,
    ) -> Self {
        RuntimeError::Shape {
            what: what.into(),
            expected: expected.into(),
            found: found.into(),
        }
    }

    /// Shorthand for [`RuntimeError::Resume`].
    pub fn resume(dir: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        RuntimeError::Resume {
            dir: dir.into(),
            message: message.into(),
        }
    }
}

impl From<tch::TchError> for RuntimeError {
    fn from(e: tch::TchError) -> Self {
        RuntimeError::Api(e.into())
    }
}

impl From<RuntimeError> for VadfError {
    fn from(e: RuntimeError) -> Self {
        match e {
            RuntimeError::Config { file, key, message } => VadfError::Config { file, key, message },
            RuntimeError::Shape {
                what,
                expected,
                found,
            } => VadfError::shape(what, expected, found),
            RuntimeError::Observation(m) => VadfError::invalid("observation", m),
            RuntimeError::Resume { dir, message } => {
                VadfError::invalid("resume", format!("{}: {message}", dir.display()))
            }
            RuntimeError::Invalid { what, message } => VadfError::invalid(what, message),
            RuntimeError::Io { path, source } => VadfError::io(path, source),
            RuntimeError::Api(e) => e,
            RuntimeError::Dist(e) => VadfError::invalid("distributed training", e.to_string()),
        }
    }
}

/// Formats an error with its chain of causes, one line.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        let c_s = c.to_string();
        if !s.contains(&c_s) {
            s.push_str(": ");
            s.push_str(&c_s);
        }
        src = c.source();
    }
    s
}
