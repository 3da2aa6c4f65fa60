//! Loading dynamic plugin libraries. A library a config names is loaded
//! only when the user allowed it ([`load_allowed`], [`crate::allow`]).
//! Every header field is checked before anything in the library runs beyond
//! its entry function; a refused library registers nothing, is reported,
//! and the process carries on.
//!
//! Libraries are never unloaded, structurally: the handle is leaked to a
//! `&'static` and the library is opened with `RTLD_NODELETE`, so no
//! `dlclose` (ours or anyone's) unmaps it. What a library hands the host may
//! point into it until exit: entry names and descriptions are `&'static str`,
//! trait objects, their futures and boxed errors have their vtables there,
//! panic messages are leaked from there. Counting references (an
//! `Arc<Library>` per object) would miss the strings and the errors, which
//! outlive the objects that made them.
use std::path::Path;

use crate::allow::AllowList;
use vadf_api::abi::{check_header, HeaderFields, PluginHeader, ENTRY_SYMBOL};
use vadf_api::{Origin, PluginKind, Registrar, Registry, Result, VadfError};

/// What a loaded library added.
#[derive(Debug, Clone)]
pub struct LoadedLibrary {
    /// The header as read.
    pub header: HeaderFields,
    /// `(kind, name)` of each plugin it registered.
    pub plugins: Vec<(PluginKind, &'static str)>,
}

/// Loads the library at `path`, which `named_by` (a config file) asks for,
/// if `allow` allows it; otherwise the refusal names the library and says
/// how to allow it.
pub fn load_allowed(
    path: &Path,
    registry: &mut Registry,
    allow: &AllowList,
    named_by: &Path,
) -> Result<LoadedLibrary> {
    let Ok(canonical) = crate::allow::canonical(path) else {
        // No such file: load_library says so, and how to build one.
        return load_library(path, registry);
    };
    if !allow.allows(&canonical) {
        return Err(VadfError::PluginRefused {
            library: canonical.clone(),
            field: "allow".into(),
            expected: allow.how_to_allow(&canonical),
            found: format!(
                "not allowed (named by `[plugins] load` in {})",
                named_by.display()
            ),
        });
    }
    load_library(&canonical, registry)
}

/// Loads one plugin library into `registry`: all its plugins, or none. The
/// caller decided it may be loaded (a config's libraries go through
/// [`load_allowed`]).
pub fn load_library(path: &Path, registry: &mut Registry) -> Result<LoadedLibrary> {
    let refuse = |field: &str, expected: &str, found: String| VadfError::PluginRefused {
        library: path.to_path_buf(),
        field: field.into(),
        expected: expected.into(),
        found,
    };
    if !path.is_file() {
        return Err(refuse(
            "file",
            "an existing shared library file",
            "no such file (build the plugin with `cargo build`, then point `[plugins] load` at target/<profile>/lib<name>.so)".into(),
        ));
    }
    let lib = open_forever(path).map_err(|e| {
        refuse(
            "library",
            "a loadable shared library (ELF .so for this target)",
            crate::error_chain(&e),
        )
    })?;
    // SAFETY: the symbol's type is fixed by the ABI (every header version).
    let entry: libloading::Symbol<'static, extern "C" fn() -> *const PluginHeader> =
        unsafe { lib.get(ENTRY_SYMBOL) }.map_err(|e| {
            refuse(
                "entry symbol",
                "an exported `vadf_plugin_entry_v1` (use vadf_api::export_plugin!)",
                crate::error_chain(&e),
            )
        })?;
    let header_ptr = entry();
    // SAFETY: check_header reads only magic and version until both match ours.
    let header = unsafe { check_header(path, header_ptr)? };
    let mut registrar = Registrar::new();
    // SAFETY: the header was checked: same ABI, same compiler, same vadf-api.
    let register = unsafe { (*header_ptr).register };
    // SAFETY: as above; the register function catches its own panics.
    let failure = unsafe { register(&mut registrar) };
    if !failure.is_null() {
        return Err(VadfError::Panicked {
            plugin: format!("plugin library {} (register)", path.display()),
            // SAFETY: a leaked, never-freed string from a never-unloaded library.
            message: unsafe { failure.as_str() }.to_string(),
        });
    }
    let plugins = registry.add_library(registrar, Origin::Library(path.to_path_buf()))?;
    tracing::info!(library = %path.display(), plugin = %header.plugin_name, count = plugins.len(), "loaded plugin library");
    Ok(LoadedLibrary { header, plugins })
}

/// Opens a library that stays mapped until the process exits.
fn open_forever(
    path: &Path,
) -> std::result::Result<&'static libloading::Library, libloading::Error> {
    use libloading::os::unix::{Library, RTLD_LOCAL, RTLD_NOW};
    // SAFETY: loading runs the library's initialisers; that is the one thing
    // we must trust before the header can be read. Rust cdylibs have none
    // beyond what their own crates register.
    let lib = unsafe { Library::open(Some(path), RTLD_NOW | RTLD_LOCAL | libc::RTLD_NODELETE) }?;
    Ok(Box::leak(Box::new(lib.into())))
}
