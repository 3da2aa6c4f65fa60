//! `manifest.json`: every file of a checkpoint with its size and SHA-256,
//! written last into the temporary directory and checked when a file is read,
//! so a flipped bit or a partial copy is an error naming the file.
use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::files;
use crate::error::{Result, RuntimeError};

/// The manifest format this vadf writes and reads.
const FORMAT: u32 = 1;

/// One file of a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    /// File name inside the checkpoint directory.
    pub name: String,
    /// Size in bytes.
    pub size: u64,
    /// SHA-256 of the contents, lowercase hex.
    pub sha256: String,
}

/// The contents of `manifest.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Manifest format (1).
    pub format: u32,
    /// Every file but the manifest, sorted by name.
    pub files: Vec<FileEntry>,
}

/// Size and SHA-256 (hex) of a file.
fn digest(path: &Path) -> Result<(u64, String)> {
    let mut f = fs::File::open(path).map_err(|e| RuntimeError::io(path, e))?;
    let mut h = Sha256::new();
    let size = std::io::copy(&mut f, &mut h).map_err(|e| RuntimeError::io(path, e))?;
    let hex = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    Ok((size, hex))
}

/// Writes the manifest of every file in `dir` (not synced: the caller syncs
/// the directory tree).
pub fn write(dir: &Path) -> Result<()> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .map_err(|e| RuntimeError::io(dir, e))?
        .map(|e| {
            e.map(|e| e.file_name().to_string_lossy().into_owned())
                .map_err(|e| RuntimeError::io(dir, e))
        })
        .collect::<Result<_>>()?;
    names.retain(|n| n != files::MANIFEST);
    names.sort();
    let mut entries = Vec::with_capacity(names.len());
    for name in names {
        let (size, sha256) = digest(&dir.join(&name))?;
        entries.push(FileEntry { name, size, sha256 });
    }
    let m = Manifest {
        format: FORMAT,
        files: entries,
    };
    let js = serde_json::to_string_pretty(&m)
        .map_err(|e| RuntimeError::invalid(files::MANIFEST, e.to_string()))?;
    let p = dir.join(files::MANIFEST);
    fs::write(&p, js).map_err(|e| RuntimeError::io(&p, e))
}

/// The manifest of `dir`; `None` for a checkpoint written before vadf wrote
/// manifests.
pub fn read(dir: &Path) -> Result<Option<Manifest>> {
    let p = dir.join(files::MANIFEST);
    let text = match fs::read_to_string(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(RuntimeError::io(&p, e)),
    };
    let m: Manifest = serde_json::from_str(&text).map_err(|e| {
        RuntimeError::invalid(
            p.display().to_string(),
            format!("not a readable checkpoint manifest (corrupt?): {e}"),
        )
    })?;
    if m.format != FORMAT {
        return Err(RuntimeError::invalid(
            p.display().to_string(),
            format!(
                "manifest format {} is not the format {FORMAT} this vadf reads",
                m.format
            ),
        ));
    }
    Ok(Some(m))
}

/// Checks the file `name` of `dir` against the manifest: listed, same size,
/// same SHA-256. A checkpoint without a manifest (older vadf) is read
/// unchecked, with a warning.
pub fn verify(dir: &Path, name: &str) -> Result<()> {
    let path = dir.join(name);
    let Some(m) = read(dir)? else {
        tracing::warn!(
            "{} has no {}: written by an older vadf, its files are not checked",
            dir.display(),
            files::MANIFEST
        );
        return Ok(());
    };
    let bad = |message: String| RuntimeError::invalid(path.display().to_string(), message);
    let entry = m.files.iter().find(|f| f.name == name).ok_or_else(|| {
        bad(format!(
            "not listed in {}: the file was added after the checkpoint was written",
            files::MANIFEST
        ))
    })?;
    let (size, sha) = digest(&path)?;
    let fix = "restore the checkpoint from a copy or use another one (e.g. an earlier step_*)";
    if size != entry.size {
        return Err(bad(format!(
            "{size} bytes, {} says {}: the file is corrupt (truncated or overwritten); {fix}",
            files::MANIFEST,
            entry.size
        )));
    }
    if sha != entry.sha256 {
        return Err(bad(format!(
            "SHA-256 {sha} differs from {}'s {}: the file is corrupt \
             (a flipped bit, a partial copy or an edit); {fix}",
            files::MANIFEST,
            entry.sha256
        )));
    }
    Ok(())
}
