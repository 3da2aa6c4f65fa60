//! Bounds on what dataset files declare: the memory cap (`[dataset] max_bytes`),
//! checked size arithmetic, and metadata paths kept inside the dataset root.
use std::path::{Component, Path, PathBuf};

use crate::DataError;

/// Default of `[dataset] max_bytes`: 8 GiB.
pub const DEFAULT_MAX_BYTES: u64 = 8 << 30;

/// The most one stored byte may decode to (blosc/zstd on constant data stays
/// well below this); a file declaring more is refused as forged.
pub(crate) const MAX_RATIO: u64 = 1 << 16;

/// Declared sizes up to this need no stored bytes behind them (fill values).
pub(crate) const FILL_FLOOR: u64 = 1 << 20;

/// Widest `{name:0Nd}` field a LeRobot path template may ask for.
pub(crate) const MAX_TEMPLATE_WIDTH: usize = 32;

/// The serde default of `max_bytes`.
pub(crate) fn default_max_bytes() -> u64 {
    DEFAULT_MAX_BYTES
}

/// `config_error` text for a `max_bytes` of 0, else `None`.
pub(crate) fn check_max_bytes(max_bytes: u64) -> Option<String> {
    (max_bytes == 0).then(|| {
        format!(
            "0 bytes; give the memory cap in bytes, e.g. {DEFAULT_MAX_BYTES} (8 GiB, the default)"
        )
    })
}

/// `n` bytes in binary units, for messages.
fn human(n: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let i = ((64 - n.leading_zeros()).saturating_sub(1) / 10) as usize;
    if i == 0 {
        return format!("{n} B");
    }
    format!("{:.1} {}", n as f64 / (1u64 << (10 * i)) as f64, units[i])
}

/// The text of [`DataError::OverCap`].
pub(crate) fn over_cap_message(declared: u64, total: u64, cap: u64) -> String {
    let before = if total > declared {
        format!(
            "; with the {} bytes read before it that is {total}",
            total - declared
        )
    } else {
        String::new()
    };
    let suggest = total.div_ceil(1 << 30).saturating_mul(1 << 30);
    format!(
        "declares {declared} bytes ({}){before}, over the memory cap max_bytes = {cap} ({}); \
         if the dataset is genuine, raise `max_bytes` in its [dataset] table, e.g. max_bytes = {suggest}",
        human(declared),
        human(cap)
    )
}

/// The memory a dataset may take, charged as its files declare sizes.
#[derive(Debug, Clone)]
pub(crate) struct Budget {
    cap: u64,
    used: std::cell::Cell<u64>,
}

impl Budget {
    /// A budget of `cap` bytes.
    pub(crate) fn new(cap: u64) -> Self {
        Budget {
            cap,
            used: std::cell::Cell::new(0),
        }
    }

    /// The cap in bytes.
    pub(crate) fn cap(&self) -> u64 {
        self.cap
    }

    /// Charges `bytes` that `what` in `path` declares and will be kept.
    pub(crate) fn charge(&self, path: &Path, what: &str, bytes: u64) -> Result<(), DataError> {
        let total = self.used.get().saturating_add(bytes);
        self.over(path, what, bytes, total)?;
        self.used.set(total);
        Ok(())
    }

    /// Checks one transient allocation of `bytes` against the cap.
    pub(crate) fn check(&self, path: &Path, what: &str, bytes: u64) -> Result<(), DataError> {
        self.over(path, what, bytes, bytes)
    }

    fn over(&self, path: &Path, what: &str, declared: u64, total: u64) -> Result<(), DataError> {
        if total <= self.cap {
            return Ok(());
        }
        Err(DataError::OverCap {
            path: path.to_path_buf(),
            what: what.to_string(),
            declared,
            total,
            cap: self.cap,
        })
    }
}

/// `unit` × the product of `dims` without overflow; a zero dimension is an error.
pub(crate) fn product(path: &Path, what: &str, dims: &[u64], unit: u64) -> Result<u64, DataError> {
    let bad = |message: String| DataError::Inconsistent {
        path: path.to_path_buf(),
        key: what.to_string(),
        message,
    };
    if let Some(i) = dims.iter().position(|&d| d == 0) {
        return Err(bad(format!(
            "shape {dims:?} has size 0 on axis {i}; an empty axis holds no data"
        )));
    }
    dims.iter()
        .try_fold(unit, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| {
            bad(format!(
                "shape {dims:?} overflows 64 bits; the metadata is corrupt"
            ))
        })
}

/// A file-provided count as `usize`, or an error naming it.
pub(crate) fn to_usize(path: &Path, what: &str, v: u64) -> Result<usize, DataError> {
    usize::try_from(v).map_err(|_| DataError::Inconsistent {
        path: path.to_path_buf(),
        key: what.to_string(),
        message: format!("{v} does not fit this machine's address space"),
    })
}

/// `root/rel` for a path taken from dataset metadata, refused unless it stays
/// inside `root`: no absolute path, no `..`, no symlink resolving outside
/// (except into the `blobs/` of a huggingface_hub cache whose snapshot `root` is).
pub(crate) fn inside(root: &Path, rel: &str, what: &str) -> Result<PathBuf, DataError> {
    let refuse = |why: &str| DataError::Inconsistent {
        path: root.to_path_buf(),
        key: what.to_string(),
        message: format!(
            "`{rel}` {why}; paths in dataset metadata must stay inside the dataset root"
        ),
    };
    let lexical_escape = Path::new(rel)
        .components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir));
    if rel.is_empty() || lexical_escape || rel.contains('\\') {
        return Err(refuse("is empty, absolute or has `..`/`\\` components"));
    }
    let full = root.join(rel);
    contained(root, &full)?;
    Ok(full)
}

/// Errors unless `file` (when it exists) resolves inside `root`, or into the
/// `blobs/` of the huggingface_hub cache repo whose snapshot `root` is.
pub(crate) fn contained(root: &Path, file: &Path) -> Result<(), DataError> {
    let Ok(real) = file.canonicalize() else {
        return Ok(()); // missing: opening it reports that, naming the path
    };
    let root_real = root.canonicalize().map_err(crate::io_err(root))?;
    let hub_blobs = root_real
        .parent()
        .filter(|p| p.file_name().is_some_and(|n| n == "snapshots"))
        .and_then(Path::parent)
        .map(|repo| repo.join("blobs"));
    if real.starts_with(&root_real) || hub_blobs.is_some_and(|b| real.starts_with(b)) {
        return Ok(());
    }
    Err(DataError::Inconsistent {
        path: root.to_path_buf(),
        key: file.display().to_string(),
        message: format!(
            "resolves to {} outside the dataset root (a symlink?); copy the file into the dataset instead",
            real.display()
        ),
    })
}
