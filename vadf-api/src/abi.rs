//! The dynamic-plugin ABI. A plugin `cdylib` exports one C-ABI symbol,
//! [`ENTRY_SYMBOL`], returning a `'static` [`PluginHeader`]. The host reads
//! and checks every field before it calls anything in the library: Rust has
//! no stable ABI, so trait objects and the values they exchange may only
//! cross between builds that agree on everything that shapes them: the same
//! rustc and target, the same vadf-api code ([`API_FINGERPRINT`]), the same
//! versions of the crates whose types cross ([`DEPENDENCIES`]), the same
//! layouts of those types ([`LAYOUT`]) and the same libtorch. Config tables
//! cross as TOML text (see `registry`), so `toml` is not among them.
use std::mem::{align_of, size_of};
use std::path::Path;

use crate::registry::Registrar;
use crate::{Result, VadfError};

/// First bytes of every header.
pub const PLUGIN_MAGIC: [u8; 8] = *b"VADFPLUG";
/// Layout version of [`PluginHeader`]; bumped on any change to it.
pub const HEADER_VERSION: u32 = 2;
/// Name of the exported entry function (NUL-terminated for dlsym).
pub const ENTRY_SYMBOL: &[u8] = b"vadf_plugin_entry_v1\0";

/// This build's vadf-api version.
pub const API_VERSION: &str = env!("CARGO_PKG_VERSION");
/// Hash of this build's vadf-api code: its sources' tokens without comments,
/// whitespace or unit tests (`fingerprint.rs`), so a doc edit keeps it.
pub const API_FINGERPRINT: &str = env!("VADF_API_FINGERPRINT");
/// `rustc --version` of the compiler that built this crate.
pub const RUSTC_VERSION: &str = env!("VADF_RUSTC_VERSION");
/// The libtorch version found at build time.
pub const TORCH_VERSION: &str = env!("VADF_TORCH_VERSION");
/// Target triple.
pub const TARGET: &str = env!("VADF_TARGET");

macro_rules! dependencies {
    ($($name:literal = $version:literal $(via $parent:literal)?,)*) => {
        /// The crates whose types cross the boundary, with the version
        /// compiled in. Each is pinned exactly (`=x.y.z`) in vadf-api's
        /// Cargo.toml, so every build of this vadf-api has these versions; a
        /// test checks them against Cargo.lock.
        pub const DEPENDENCIES: &[(&str, &str)] = &[$(($name, $version)),*];
        /// [`DEPENDENCIES`] as the header carries it: `name=version;` each.
        pub const DEPENDENCIES_TEXT: &str = concat!($($name, "=", $version, ";"),*);
        /// `(crate, the crate whose types contain it)` for the indirect ones.
        #[cfg(test)]
        const VIA: &[(&str, &str)] = &[$($(($name, $parent),)?)*];
    };
}

dependencies! {
    // Tensor, VarStore, Device; TchError inside VadfError::Torch.
    "tch" = "0.26.0",
    // The C++ wrapper behind every Tensor, compiled into each side.
    "torch-sys" = "0.26.0" via "tch",
    // The error types TchError wraps.
    "zip" = "0.6.6" via "tch",
    "ndarray" = "0.16.1" via "tch",
    "safetensors" = "0.3.3" via "tch",
    // ComponentState::json (crossing as a string, but its enum layout is
    // made of the map's): vadf-api turns `preserve_order` on, so every build
    // has the same map, an IndexMap with foldhash's hasher.
    "serde_json" = "1.0.157",
    "indexmap" = "2.14.2" via "serde_json",
    "hashbrown" = "0.17.2" via "indexmap",
    "foldhash" = "0.2.0" via "serde_json",
    // rng::Rng, lent to the samplers, and what it is made of.
    "rand_chacha" = "0.9.0",
    "rand_core" = "0.9.5" via "rand_chacha",
    "ppv-lite86" = "0.2.21" via "rand_chacha",
    // Expands the signatures of Vlm's and StageOracle's async methods.
    "async-trait" = "0.1.92",
}

/// Size and alignment of every foreign type that crosses, and of the
/// vadf-api types made of them, hashed (FNV-1a). Features can change a
/// layout without changing a version (serde_json's `preserve_order` turns
/// its maps into IndexMaps, `arbitrary_precision` its numbers into strings);
/// feature unification makes them depend on the rest of each side's build.
pub const LAYOUT: u64 = layout_hash(&[
    layout_of::<tch::Tensor>(),
    layout_of::<tch::nn::VarStore>(),
    layout_of::<tch::Device>(),
    layout_of::<tch::TchError>(),
    layout_of::<serde_json::Value>(),
    layout_of::<serde_json::Map<String, serde_json::Value>>(),
    layout_of::<serde_json::Number>(),
    layout_of::<crate::rng::Rng>(),
    layout_of::<crate::ComponentState>(),
    layout_of::<crate::VadfError>(),
    layout_of::<crate::Registry>(),
    layout_of::<crate::BuildContext<'static>>(),
    layout_of::<crate::EpisodeBuffer>(),
]);

const fn layout_of<T>() -> [usize; 2] {
    [size_of::<T>(), align_of::<T>()]
}

/// FNV-1a over the sizes and alignments, in order.
pub const fn layout_hash(items: &[[usize; 2]]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    let mut i = 0;
    while i < items.len() {
        let mut j = 0;
        while j < 2 {
            h ^= items[i][j] as u64;
            h = h.wrapping_mul(0x100000001b3);
            j += 1;
        }
        i += 1;
    }
    h
}

/// A string with a C layout; points into the library's static data.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FfiStr {
    /// Start of UTF-8 bytes.
    pub ptr: *const u8,
    /// Byte length.
    pub len: usize,
}

impl FfiStr {
    /// Wraps a static string.
    pub const fn new(s: &'static str) -> Self {
        FfiStr {
            ptr: s.as_ptr(),
            len: s.len(),
        }
    }

    /// The null string (success of a register call).
    pub const fn null() -> Self {
        FfiStr {
            ptr: std::ptr::null(),
            len: 0,
        }
    }

    /// Leaks a message so it outlives the call (error paths only).
    pub fn leak(s: String) -> Self {
        let s: &'static str = Box::leak(s.into_boxed_str());
        FfiStr::new(s)
    }

    /// Whether this is the null string.
    pub fn is_null(&self) -> bool {
        self.ptr.is_null()
    }

    /// Reads it back; invalid UTF-8 reads as a marker so a check fails cleanly.
    ///
    /// # Safety
    /// `ptr` must point to `len` readable bytes that live as long as `'a`.
    pub unsafe fn as_str<'a>(&self) -> &'a str {
        if self.ptr.is_null() {
            return "<null>";
        }
        let bytes = std::slice::from_raw_parts(self.ptr, self.len.min(4096));
        std::str::from_utf8(bytes).unwrap_or("<invalid utf-8>")
    }
}

/// Signature of a plugin's register function. It returns a null [`FfiStr`] on
/// success, or the message of a panic it caught: a panic cannot unwind into
/// the host, whose Rust runtime is another copy and would abort on it.
pub type RegisterFn = unsafe extern "C" fn(registrar: *mut Registrar) -> FfiStr;

/// The static header a plugin library exports.
#[repr(C)]
pub struct PluginHeader {
    /// [`PLUGIN_MAGIC`].
    pub magic: [u8; 8],
    /// [`HEADER_VERSION`].
    pub header_version: u32,
    /// The plugin's name, for messages.
    pub plugin_name: FfiStr,
    /// vadf-api version the plugin was built against.
    pub api_version: FfiStr,
    /// [`API_FINGERPRINT`] of that vadf-api.
    pub api_fingerprint: FfiStr,
    /// rustc that built the plugin.
    pub rustc_version: FfiStr,
    /// libtorch version.
    pub torch_version: FfiStr,
    /// Target triple.
    pub target: FfiStr,
    /// [`DEPENDENCIES_TEXT`].
    pub dependencies: FfiStr,
    /// [`LAYOUT`].
    pub layout: u64,
    /// Adds the plugin's factories to the registrar.
    pub register: RegisterFn,
}

// SAFETY: the header only holds pointers to immutable static data.
unsafe impl Sync for PluginHeader {}

impl PluginHeader {
    /// This build's header for a plugin called `plugin_name`.
    pub const fn new(plugin_name: &'static str, register: RegisterFn) -> Self {
        PluginHeader {
            magic: PLUGIN_MAGIC,
            header_version: HEADER_VERSION,
            plugin_name: FfiStr::new(plugin_name),
            api_version: FfiStr::new(API_VERSION),
            api_fingerprint: FfiStr::new(API_FINGERPRINT),
            rustc_version: FfiStr::new(RUSTC_VERSION),
            torch_version: FfiStr::new(TORCH_VERSION),
            target: FfiStr::new(TARGET),
            dependencies: FfiStr::new(DEPENDENCIES_TEXT),
            layout: LAYOUT,
            register,
        }
    }
}

/// The fields of a header as the host reads them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeaderFields {
    /// Header layout version.
    pub header_version: u32,
    /// Plugin name.
    pub plugin_name: String,
    /// vadf-api version.
    pub api_version: String,
    /// vadf-api fingerprint.
    pub api_fingerprint: String,
    /// rustc version.
    pub rustc_version: String,
    /// torch version.
    pub torch_version: String,
    /// target triple.
    pub target: String,
    /// `name=version;` of the crossing crates.
    pub dependencies: String,
    /// Layout hash.
    pub layout: u64,
}

/// Checks a header field by field before anything in the library is called:
/// magic and header version first (the rest is read only once the layout is
/// known to be ours), then target, rustc, vadf-api version and fingerprint,
/// each crossing crate's version, the layouts and libtorch.
///
/// # Safety
/// `header` must point to readable memory of at least the size of the magic
/// and version fields; the other fields are read only if those match.
pub unsafe fn check_header(library: &Path, header: *const PluginHeader) -> Result<HeaderFields> {
    let refuse = |field: &str, expected: String, found: String| VadfError::PluginRefused {
        library: library.to_path_buf(),
        field: field.into(),
        expected,
        found,
    };
    if header.is_null() {
        return Err(refuse(
            "header",
            "a non-null header pointer".into(),
            "null".into(),
        ));
    }
    let magic = std::ptr::read_unaligned(std::ptr::addr_of!((*header).magic));
    if magic != PLUGIN_MAGIC {
        return Err(refuse(
            "magic",
            format!("{:?}", String::from_utf8_lossy(&PLUGIN_MAGIC)),
            format!("{:?}", String::from_utf8_lossy(&magic)),
        ));
    }
    let hv = std::ptr::read_unaligned(std::ptr::addr_of!((*header).header_version));
    if hv != HEADER_VERSION {
        return Err(refuse(
            "header_version",
            HEADER_VERSION.to_string(),
            hv.to_string(),
        ));
    }
    let h = &*header;
    let fields = HeaderFields {
        header_version: hv,
        plugin_name: h.plugin_name.as_str().to_string(),
        api_version: h.api_version.as_str().to_string(),
        api_fingerprint: h.api_fingerprint.as_str().to_string(),
        rustc_version: h.rustc_version.as_str().to_string(),
        torch_version: h.torch_version.as_str().to_string(),
        target: h.target.as_str().to_string(),
        dependencies: h.dependencies.as_str().to_string(),
        layout: h.layout,
    };
    let exact = |field: &str, want: &str, got: &str| {
        if want == got {
            Ok(())
        } else {
            Err(refuse(field, want.into(), got.into()))
        }
    };
    exact("target", TARGET, &fields.target)?;
    exact("rustc_version", RUSTC_VERSION, &fields.rustc_version)?;
    if !api_compatible(API_VERSION, &fields.api_version) {
        return Err(refuse(
            "api_version",
            format!(
                "vadf-api {} (same major, or same minor before 1.0)",
                API_VERSION
            ),
            fields.api_version,
        ));
    }
    exact("api_fingerprint", API_FINGERPRINT, &fields.api_fingerprint)?;
    check_dependencies(&fields.dependencies).map_err(|(f, e, g)| refuse(&f, e, g))?;
    if fields.layout != LAYOUT {
        return Err(refuse(
            "layout",
            format!("{LAYOUT:016x} (same features of the crossing crates)"),
            format!("{:016x}", fields.layout),
        ));
    }
    exact("torch_version", TORCH_VERSION, &fields.torch_version)?;
    Ok(fields)
}

/// Compares a header's `name=version;` list with [`DEPENDENCIES`]: the first
/// crate whose version differs (or is missing) is the refused field.
fn check_dependencies(text: &str) -> std::result::Result<(), (String, String, String)> {
    let theirs: Vec<(&str, &str)> = text
        .split(';')
        .filter(|s| !s.is_empty())
        .map(|s| s.split_once('=').unwrap_or((s, "")))
        .collect();
    for (name, version) in DEPENDENCIES {
        let found = theirs
            .iter()
            .find(|(n, _)| n == name)
            .map_or("(not listed)", |(_, v)| v);
        if found != *version {
            return Err((
                format!("dependency `{name}`"),
                format!("{name} {version}"),
                format!("{name} {found}"),
            ));
        }
    }
    if text != DEPENDENCIES_TEXT {
        return Err(("dependencies".into(), DEPENDENCIES_TEXT.into(), text.into()));
    }
    Ok(())
}

/// Cargo's semver compatibility: same major, or same minor while major is 0.
pub fn api_compatible(host: &str, plugin: &str) -> bool {
    let parse = |s: &str| -> Option<(u64, u64)> {
        let mut it = s.split('.');
        Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
    };
    match (parse(host), parse(plugin)) {
        (Some((0, a)), Some((0, b))) => a == b,
        (Some((a, _)), Some((b, _))) => a == b && a != 0,
        _ => false,
    }
}

/// Exports a plugin library's entry point. `$register` is a
/// `fn(&mut vadf_api::Registrar)` that adds the library's plugins; every
/// object their factories build is wrapped in [`crate::guard::Guarded`] by
/// the registrar, so a panic anywhere in the plugin becomes an error.
///
/// ```ignore
/// fn register(r: &mut vadf_api::Registrar) { r.add(MY_ENTRY); }
/// vadf_api::export_plugin!("my-plugin", register);
/// ```
#[macro_export]
macro_rules! export_plugin {
    ($name:expr, $register:path) => {
        #[doc(hidden)]
        unsafe extern "C" fn __vadf_register(
            registrar: *mut $crate::Registrar,
        ) -> $crate::abi::FfiStr {
            // SAFETY: the host passes a valid, exclusive registrar.
            $crate::abi::register_guarded(unsafe { &mut *registrar }, $register)
        }

        #[doc(hidden)]
        static __VADF_PLUGIN_HEADER: $crate::abi::PluginHeader =
            $crate::abi::PluginHeader::new($name, __vadf_register);

        /// The plugin's entry point, read by the vadf host.
        #[no_mangle]
        pub extern "C" fn vadf_plugin_entry_v1() -> *const $crate::abi::PluginHeader {
            &__VADF_PLUGIN_HEADER
        }
    };
}

/// Runs a library's register function with its panics caught (they cannot
/// unwind into the host): a null [`FfiStr`], or the panic's message leaked.
pub fn register_guarded(registrar: &mut Registrar, register: fn(&mut Registrar)) -> FfiStr {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| register(registrar))) {
        Ok(()) => FfiStr::null(),
        Err(p) => FfiStr::leak(crate::error::panic_message(&*p)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn semver_rules() {
        assert!(api_compatible("0.1.0", "0.1.7"));
        assert!(!api_compatible("0.1.0", "0.2.0"));
        assert!(api_compatible("1.2.0", "1.0.3"));
        assert!(!api_compatible("1.2.0", "2.0.0"));
        assert!(!api_compatible("0.1.0", "garbage"));
    }

    #[test]
    fn baked_versions_are_known() {
        assert!(RUSTC_VERSION.starts_with("rustc "));
        assert!(!TARGET.is_empty());
        assert_ne!(
            TORCH_VERSION, "unknown",
            "build vadf-api with the tch environment (scripts/env.sh)"
        );
    }

    #[test]
    fn dependency_lists_are_compared_crate_by_crate() {
        assert_eq!(check_dependencies(DEPENDENCIES_TEXT), Ok(()));
        let other = DEPENDENCIES_TEXT.replace("serde_json=1.0.157", "serde_json=1.0.99");
        let (field, expected, found) = check_dependencies(&other).unwrap_err();
        assert_eq!(field, "dependency `serde_json`");
        assert_eq!(
            (expected.as_str(), found.as_str()),
            ("serde_json 1.0.157", "serde_json 1.0.99")
        );
        let (field, _, found) = check_dependencies("tch=0.26.0;").unwrap_err();
        assert_eq!(
            (field.as_str(), found.as_str()),
            ("dependency `torch-sys`", "torch-sys (not listed)")
        );
        let extra = format!("{DEPENDENCIES_TEXT}toml=1.2.3;");
        assert_eq!(check_dependencies(&extra).unwrap_err().0, "dependencies");
    }

    #[test]
    fn layout_hash_sees_every_size_and_alignment() {
        let base = layout_hash(&[[24, 8], [16, 8]]);
        assert_ne!(base, layout_hash(&[[72, 8], [16, 8]]));
        assert_ne!(base, layout_hash(&[[24, 8], [16, 16]]));
        assert_ne!(base, layout_hash(&[[16, 8], [24, 8]]));
    }

    /// Each crossing crate is pinned exactly in vadf-api's Cargo.toml, and
    /// the versions declared above are the ones Cargo.lock resolved, for
    /// vadf-api and for the crate that exposes the indirect ones.
    #[test]
    fn dependencies_are_pinned_and_are_what_cargo_lock_resolved() {
        let here = Path::new(env!("CARGO_MANIFEST_DIR"));
        let read = |p: &Path| -> toml::Table {
            let text =
                std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        };
        let manifest = read(&here.join("Cargo.toml"));
        let workspace = read(&here.join("../Cargo.toml"));
        let lock = read(&here.join("../Cargo.lock"));
        let packages: Vec<&toml::Table> = lock["package"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p.as_table().unwrap())
            .collect();
        let field = |p: &toml::Table, k: &str| p[k].as_str().unwrap().to_string();
        // The version of `dep` that package `name` (at `version`, when given) depends on.
        let resolved = |name: &str, version: Option<&str>, dep: &str| -> String {
            let pkg = packages
                .iter()
                .find(|p| {
                    field(p, "name") == name && version.is_none_or(|v| field(p, "version") == v)
                })
                .unwrap_or_else(|| panic!("{name} is not in Cargo.lock"));
            let entry = pkg["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_str().unwrap())
                .find(|d| d.split(' ').next() == Some(dep))
                .unwrap_or_else(|| panic!("{name} does not depend on {dep} in Cargo.lock"));
            match entry.split_once(' ') {
                Some((_, v)) => v.to_string(),
                None => packages
                    .iter()
                    .find(|p| field(p, "name") == dep)
                    .map(|p| field(p, "version"))
                    .unwrap(),
            }
        };
        for (name, version) in DEPENDENCIES {
            let decl = &manifest["dependencies"][*name];
            let decl = if decl.get("workspace").is_some() {
                &workspace["workspace"]["dependencies"][*name]
            } else {
                decl
            };
            let req = decl.as_str().or_else(|| decl.get("version")?.as_str());
            assert_eq!(
                req,
                Some(format!("={version}").as_str()),
                "{name} is not pinned as ={version}"
            );
            assert_eq!(
                &resolved("vadf-api", None, name),
                version,
                "{name} in Cargo.lock"
            );
        }
        for (name, parent) in VIA {
            let parent_version = DEPENDENCIES.iter().find(|(n, _)| n == parent).unwrap().1;
            let version = DEPENDENCIES.iter().find(|(n, _)| n == name).unwrap().1;
            assert_eq!(
                resolved(parent, Some(parent_version), name),
                version,
                "{parent} {parent_version} uses another {name} than vadf-api pins"
            );
        }
    }
}
