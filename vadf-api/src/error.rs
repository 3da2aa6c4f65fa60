//! The one error type every trait method returns.
use std::path::PathBuf;

/// Result with [`VadfError`].
pub type Result<T, E = VadfError> = std::result::Result<T, E>;

/// Everything that can go wrong across the VADF API. Plugin crates keep their
/// own error enum and convert into [`VadfError::Plugin`].
#[derive(Debug, thiserror::Error)]
pub enum VadfError {
    /// A configuration value is wrong; names the file, the key path and what is valid.
    #[error("{file}: `{key}`: {message}")]
    Config {
        /// Config file the value came from (or `<inline>`).
        file: PathBuf,
        /// Dotted key path, e.g. `backbone.down_dims`.
        key: String,
        /// What was wrong and what would be valid.
        message: String,
    },
    /// No plugin of this kind has this name.
    #[error("{file}: `{key}`: unknown {kind} plugin `{name}`; valid choices: {valid}")]
    UnknownPlugin {
        /// Config file.
        file: PathBuf,
        /// Key path of the component table.
        key: String,
        /// Plugin kind, e.g. `denoiser`.
        kind: String,
        /// The name that was asked for.
        name: String,
        /// Comma-separated registered names of that kind.
        valid: String,
    },
    /// A dynamic plugin library was refused before anything in it was called.
    #[error("plugin library {library}: {field}: expected {expected}, found {found}")]
    PluginRefused {
        /// Path of the library.
        library: PathBuf,
        /// The header field (or step) that failed, e.g. `rustc_version`.
        field: String,
        /// What the host needs.
        expected: String,
        /// What the library has.
        found: String,
    },
    /// Two plugins registered the same kind and name.
    #[error("duplicate {kind} plugin `{name}`: first from {first}, again from {second}")]
    DuplicatePlugin {
        /// Plugin kind.
        kind: String,
        /// Plugin name.
        name: String,
        /// Where the first registration came from.
        first: String,
        /// Where the second came from.
        second: String,
    },
    /// A tensor or array has the wrong shape.
    #[error("shape mismatch for {tensor}: expected {expected}, found {found}")]
    Shape {
        /// Which tensor.
        tensor: String,
        /// Expected shape, human-readable.
        expected: String,
        /// Found shape.
        found: String,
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
    /// libtorch reported an error.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    /// A plugin failed; carries the plugin's own error.
    #[error("{plugin}: {source}")]
    Plugin {
        /// Plugin (crate or kind/name) that failed.
        plugin: String,
        /// The plugin's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A plugin panicked; the panic was caught at the boundary.
    #[error("{plugin} panicked: {message}")]
    Panicked {
        /// Plugin that panicked.
        plugin: String,
        /// The panic payload, if it was a string.
        message: String,
    },
}

impl VadfError {
    /// Shorthand for [`VadfError::Invalid`].
    pub fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        VadfError::Invalid {
            what: what.into(),
            message: message.into(),
        }
    }

    /// Shorthand for [`VadfError::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        VadfError::Io {
            path: path.into(),
            source,
        }
    }

    /// Shorthand for [`VadfError::Shape`].
    pub fn shape(
        tensor: impl Into<String>,
        expected: impl Into<String>,
        found: impl Into<String>,
    ) -> Self {
        VadfError::Shape {
            tensor: tensor.into(),
            expected: expected.into(),
            found: found.into(),
        }
    }

    /// Wraps a plugin crate's error.
    pub fn plugin(
        plugin: impl Into<String>,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        VadfError::Plugin {
            plugin: plugin.into(),
            source: Box::new(source),
        }
    }
}

/// Turns a caught panic payload into a message.
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "non-string panic payload".into()
    }
}
