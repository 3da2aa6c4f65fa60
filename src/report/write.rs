//! Writing report files: text, JSON, and the error of a plot that failed.
use std::path::Path;

use serde::Serialize;
use vadf_api::{Result, VadfError};

/// Writes a text file crash-safely (`vadf_api::atomic::write_atomic`); the
/// error names it.
pub fn write_text(path: &Path, s: &str) -> Result<()> {
    vadf_api::atomic::write_atomic(path, s.as_bytes())
}

/// Writes `v` as pretty JSON; the error names the file.
pub fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let s = serde_json::to_string_pretty(v)
        .map_err(|e| VadfError::invalid(path.display().to_string(), e.to_string()))?;
    write_text(path, &s)
}

/// An error constructor for a plot that could not be drawn into `path`.
pub(crate) fn perr<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> VadfError + '_ {
    move |e| VadfError::invalid(format!("plot {}", path.display()), e.to_string())
}
