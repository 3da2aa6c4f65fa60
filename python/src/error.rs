//! `vadf.VadfError` and its subclasses: every error of the runtime and of the
//! plugins reaches Python as one of them, with the message the CLI prints,
//! and a panic anywhere below becomes `vadf.PanickedError` (none unwinds into
//! the interpreter).
use std::panic::{catch_unwind, AssertUnwindSafe};

use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use vadf_api::VadfError;
use vadf_runtime::{error_chain, RuntimeError};

create_exception!(
    vadf,
    VadfErrorPy,
    PyException,
    "Base class of every error vadf raises."
);
create_exception!(
    vadf,
    ConfigError,
    VadfErrorPy,
    "A configuration value is wrong (names the file, the key path and what is valid)."
);
create_exception!(
    vadf,
    UnknownPluginError,
    ConfigError,
    "No plugin of this kind has this name (lists the valid ones)."
);
create_exception!(
    vadf,
    PluginRefusedError,
    VadfErrorPy,
    "A dynamic plugin library was refused before anything in it ran."
);
create_exception!(
    vadf,
    ShapeError,
    VadfErrorPy,
    "A tensor, array or observation has the wrong shape."
);
create_exception!(
    vadf,
    InvalidError,
    VadfErrorPy,
    "A value is not usable (NaN, out of range, empty...)."
);
create_exception!(
    vadf,
    IoError,
    VadfErrorPy,
    "A file could not be read or written."
);
create_exception!(vadf, TorchError, VadfErrorPy, "libtorch reported an error.");
create_exception!(
    vadf,
    PluginError,
    VadfErrorPy,
    "A plugin failed (carries the plugin's own message)."
);
create_exception!(
    vadf,
    PanickedError,
    VadfErrorPy,
    "Native code panicked; the panic was caught at the boundary."
);
create_exception!(
    vadf,
    ResumeError,
    VadfErrorPy,
    "A checkpoint cannot be used by this run."
);

/// The Python exception of an API error, with its full message (causes included).
pub fn api_error(e: VadfError) -> PyErr {
    let msg = error_chain(&e);
    match e {
        VadfError::Config { .. } => ConfigError::new_err(msg),
        VadfError::UnknownPlugin { .. } => UnknownPluginError::new_err(msg),
        VadfError::PluginRefused { .. } | VadfError::DuplicatePlugin { .. } => {
            PluginRefusedError::new_err(msg)
        }
        VadfError::Shape { .. } => ShapeError::new_err(msg),
        VadfError::Invalid { .. } => InvalidError::new_err(msg),
        VadfError::Io { .. } => IoError::new_err(msg),
        VadfError::Torch(_) => TorchError::new_err(msg),
        VadfError::Plugin { .. } => PluginError::new_err(msg),
        VadfError::Panicked { .. } => PanickedError::new_err(msg),
    }
}

/// The Python exception of a runtime error.
pub fn runtime_error(e: RuntimeError) -> PyErr {
    let msg = error_chain(&e);
    match e {
        RuntimeError::Api(e) => api_error(e),
        RuntimeError::Config { .. } => ConfigError::new_err(msg),
        RuntimeError::Shape { .. } => ShapeError::new_err(msg),
        // (the Python package does not train data parallel; a rank error is invalid input there)
        RuntimeError::Observation(_) | RuntimeError::Invalid { .. } | RuntimeError::Dist(_) => {
            InvalidError::new_err(msg)
        }
        RuntimeError::Resume { .. } => ResumeError::new_err(msg),
        RuntimeError::Io { .. } => IoError::new_err(msg),
    }
}

/// A `vadf.InvalidError` about `what`.
pub fn invalid(what: &str, message: impl std::fmt::Display) -> PyErr {
    InvalidError::new_err(format!("invalid {what}: {message}"))
}

/// Runs `f` with the GIL released, turning a panic into `PanickedError`
/// (`what` names the call) and an error into its exception.
pub fn call<T: Send, E: Into<Raise> + Send>(
    py: Python<'_>,
    what: &str,
    f: impl FnOnce() -> Result<T, E> + Send,
) -> PyResult<T> {
    py.allow_threads(|| catch_unwind(AssertUnwindSafe(f)))
        .map_err(|p| {
            PanickedError::new_err(format!(
                "{what} panicked: {}",
                vadf_api::error::panic_message(&*p)
            ))
        })?
        .map_err(|e| e.into().0)
}

/// Any error this crate raises, as the exception it becomes.
pub struct Raise(pub PyErr);

impl From<VadfError> for Raise {
    fn from(e: VadfError) -> Self {
        Raise(api_error(e))
    }
}

impl From<RuntimeError> for Raise {
    fn from(e: RuntimeError) -> Self {
        Raise(runtime_error(e))
    }
}

impl From<tch::TchError> for Raise {
    fn from(e: tch::TchError) -> Self {
        Raise(api_error(VadfError::Torch(e)))
    }
}

impl From<PyErr> for Raise {
    fn from(e: PyErr) -> Self {
        Raise(e)
    }
}

/// Adds the exception classes to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("VadfError", py.get_type::<VadfErrorPy>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("UnknownPluginError", py.get_type::<UnknownPluginError>())?;
    m.add("PluginRefusedError", py.get_type::<PluginRefusedError>())?;
    m.add("ShapeError", py.get_type::<ShapeError>())?;
    m.add("InvalidError", py.get_type::<InvalidError>())?;
    m.add("IoError", py.get_type::<IoError>())?;
    m.add("TorchError", py.get_type::<TorchError>())?;
    m.add("PluginError", py.get_type::<PluginError>())?;
    m.add("PanickedError", py.get_type::<PanickedError>())?;
    m.add("ResumeError", py.get_type::<ResumeError>())?;
    Ok(())
}
