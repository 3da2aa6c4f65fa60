//! Which dynamic plugin libraries may be loaded. Loading a library runs its
//! code, so naming one in a config (or in a checkpoint's saved config) is
//! not enough: the user allows it, per run (`--allow-plugin PATH`) or for
//! good in the allow-list file (`$XDG_CONFIG_HOME/vadf/allowed-plugins`,
//! else `~/.config/vadf/allowed-plugins`: one canonical path per line,
//! `#` comments; `vadf plugins allow PATH` adds one).
use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use vadf_api::{Result, VadfError};

/// Canonical paths of the libraries this process may load. The default
/// allows nothing.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AllowList {
    paths: BTreeSet<PathBuf>,
    file: Option<PathBuf>,
}

/// The library's canonical path (symlinks and `..` resolved).
pub fn canonical(path: &Path) -> Result<PathBuf> {
    std::fs::canonicalize(path).map_err(|e| VadfError::io(path, e))
}

impl AllowList {
    /// Nothing allowed.
    pub fn none() -> Self {
        AllowList::default()
    }

    /// The user's allow-list file: `$XDG_CONFIG_HOME/vadf/allowed-plugins`
    /// (an absolute `XDG_CONFIG_HOME` only, as the XDG spec says), else
    /// `$HOME/.config/vadf/allowed-plugins`; `None` without either.
    pub fn user_file() -> Option<PathBuf> {
        let xdg = std::env::var_os("XDG_CONFIG_HOME")
            .map(PathBuf::from)
            .filter(|p| p.is_absolute());
        let base = xdg.or_else(|| {
            std::env::var_os("HOME")
                .map(PathBuf::from)
                .filter(|p| p.is_absolute())
                .map(|h| h.join(".config"))
        })?;
        Some(base.join("vadf").join("allowed-plugins"))
    }

    /// The libraries listed in `file` (a missing file lists none).
    pub fn read_file(file: &Path) -> Result<Self> {
        let mut list = AllowList {
            file: Some(file.to_path_buf()),
            ..AllowList::default()
        };
        let text = match std::fs::read_to_string(file) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(list),
            Err(e) => return Err(VadfError::io(file, e)),
        };
        for (i, line) in text.lines().enumerate() {
            let entry = line.trim();
            if entry.is_empty() || entry.starts_with('#') {
                continue;
            }
            let p = Path::new(entry);
            if !p.is_absolute() {
                return Err(VadfError::invalid(
                    "plugin allow list",
                    format!(
                        "{} line {}: `{entry}` is not an absolute path; the list holds canonical paths, one a line (`vadf plugins allow PATH` writes them)",
                        file.display(),
                        i + 1
                    ),
                ));
            }
            // A library listed before it was built keeps its path as written.
            list.paths
                .insert(std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf()));
        }
        Ok(list)
    }

    /// The user's allow-list file (see [`AllowList::user_file`]) plus `extra`
    /// (the `--allow-plugin` paths, which must exist).
    pub fn user_and(extra: &[PathBuf]) -> Result<Self> {
        let mut list = match AllowList::user_file() {
            Some(f) => AllowList::read_file(&f)?,
            None => AllowList::none(),
        };
        for p in extra {
            list.allow(p)?;
        }
        Ok(list)
    }

    /// Allows the library at `path` (which must exist) for this process.
    pub fn allow(&mut self, path: &Path) -> Result<()> {
        self.paths.insert(canonical(path)?);
        Ok(())
    }

    /// Whether the library at canonical path `canonical` is allowed.
    pub fn allows(&self, canonical: &Path) -> bool {
        self.paths.contains(canonical)
    }

    /// How to allow `library` (canonical), for a refusal message.
    pub fn how_to_allow(&self, library: &Path) -> String {
        let file = self
            .file
            .clone()
            .or_else(AllowList::user_file)
            .map(|f| format!(" (it adds the path to {})", f.display()))
            .unwrap_or_default();
        format!(
            "a library the user allowed: pass `--allow-plugin {lib}` to this command, or allow it for good with `vadf plugins allow {lib}`{file}; loading a library runs its code, so only allow libraries you trust",
            lib = library.display()
        )
    }
}

/// Adds the canonical path of `library` (which must exist) to the
/// allow-list `file`, creating it; returns that path. An entry already
/// there is not written twice.
pub fn add_to_file(file: &Path, library: &Path) -> Result<PathBuf> {
    let lib = canonical(library)?;
    if !lib.is_file() {
        return Err(VadfError::invalid(
            "plugin library",
            format!("{} is not a file", lib.display()),
        ));
    }
    if AllowList::read_file(file)?.allows(&lib) {
        return Ok(lib);
    }
    if let Some(dir) = file.parent() {
        std::fs::create_dir_all(dir).map_err(|e| VadfError::io(dir, e))?;
    }
    let line = lib.to_str().ok_or_else(|| {
        VadfError::invalid(
            "plugin library",
            format!("{}: the allow list holds UTF-8 paths only", lib.display()),
        )
    })?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(file)
        .map_err(|e| VadfError::io(file, e))?;
    writeln!(f, "{line}").map_err(|e| VadfError::io(file, e))?;
    Ok(lib)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_is_allowed_by_default_and_a_listed_library_is() {
        let dir = tempfile::tempdir().unwrap();
        let lib = dir.path().join("libx.so");
        std::fs::write(&lib, b"").unwrap();
        let canon = canonical(&lib).unwrap();
        assert!(!AllowList::none().allows(&canon));
        let file = dir.path().join("cfg/vadf/allowed-plugins");
        assert!(!AllowList::read_file(&file).unwrap().allows(&canon));
        // Through a `..` path: the list holds the canonical one, once.
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        let roundabout = dir.path().join("sub/../libx.so");
        assert_eq!(add_to_file(&file, &roundabout).unwrap(), canon);
        add_to_file(&file, &lib).unwrap();
        let text = std::fs::read_to_string(&file).unwrap();
        assert_eq!(text.lines().count(), 1, "{text}");
        assert!(AllowList::read_file(&file).unwrap().allows(&canon));
    }

    #[test]
    fn a_relative_entry_is_an_error_naming_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("allowed-plugins");
        std::fs::write(&file, "# mine\n\nlib/libx.so\n").unwrap();
        let e = AllowList::read_file(&file).unwrap_err().to_string();
        assert!(
            e.contains("line 3") && e.contains("not an absolute path"),
            "{e}"
        );
    }
}
