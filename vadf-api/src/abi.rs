//! The dynamic-plugin ABI. A plugin `cdylib` exports one C-ABI symbol,
//! [`ENTRY_SYMBOL`], returning a `'static` [`PluginHeader`]. The host reads
//! and checks every field before it calls anything in the library: Rust has
//! no stable ABI, so trait objects may only cross between builds of the same
//! vadf-api source by the same rustc against the same tch and libtorch.
use std::path::Path;

use crate::registry::Registrar;
use crate::{Result, VadfError};

/// First bytes of every header.
pub const PLUGIN_MAGIC: [u8; 8] = *b"VADFPLUG";
/// Layout version of [`PluginHeader`]; bumped on any change to it.
pub const HEADER_VERSION: u32 = 1;
/// Name of the exported entry function (NUL-terminated for dlsym).
pub const ENTRY_SYMBOL: &[u8] = b"vadf_plugin_entry_v1\0";

/// This build's vadf-api version.
pub const API_VERSION: &str = env!("CARGO_PKG_VERSION");
/// Hash of this build's vadf-api sources.
pub const API_FINGERPRINT: &str = env!("VADF_API_FINGERPRINT");
/// `rustc --version` of the compiler that built this crate.
pub const RUSTC_VERSION: &str = env!("VADF_RUSTC_VERSION");
/// The tch version (pinned exactly in the workspace).
pub const TCH_VERSION: &str = "0.26.0";
/// The libtorch version found at build time.
pub const TORCH_VERSION: &str = env!("VADF_TORCH_VERSION");
/// Target triple.
pub const TARGET: &str = env!("VADF_TARGET");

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
    /// Fingerprint of that vadf-api's sources.
    pub api_fingerprint: FfiStr,
    /// rustc that built the plugin.
    pub rustc_version: FfiStr,
    /// tch version.
    pub tch_version: FfiStr,
    /// libtorch version.
    pub torch_version: FfiStr,
    /// Target triple.
    pub target: FfiStr,
    /// Adds the plugin's factories to the registrar.
    pub register: RegisterFn,
}

// SAFETY: the header only holds pointers to immutable static data.
unsafe impl Sync for PluginHeader {}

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
    /// tch version.
    pub tch_version: String,
    /// torch version.
    pub torch_version: String,
    /// target triple.
    pub target: String,
}

/// Checks a header field by field, in layout order, before anything in the
/// library is called: magic, header version, then the strings (read only once
/// the layout is known to be ours).
///
/// # Safety
/// `header` must point to readable memory of at least the size of the magic
/// and version fields; the string fields are read only if those match.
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
        tch_version: h.tch_version.as_str().to_string(),
        torch_version: h.torch_version.as_str().to_string(),
        target: h.target.as_str().to_string(),
    };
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
    let exact = [
        ("rustc_version", RUSTC_VERSION, &fields.rustc_version),
        ("tch_version", TCH_VERSION, &fields.tch_version),
        ("torch_version", TORCH_VERSION, &fields.torch_version),
        ("target", TARGET, &fields.target),
        ("api_fingerprint", API_FINGERPRINT, &fields.api_fingerprint),
    ];
    for (field, want, got) in exact {
        if want != got.as_str() {
            return Err(refuse(field, want.into(), got.clone()));
        }
    }
    Ok(fields)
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
/// `fn(&mut vadf_api::Registrar)` that adds the library's plugins.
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
            let r = unsafe { &mut *registrar };
            match ::std::panic::catch_unwind(::std::panic::AssertUnwindSafe(|| $register(r))) {
                Ok(()) => $crate::abi::FfiStr::null(),
                Err(p) => $crate::abi::FfiStr::leak($crate::error::panic_message(&*p)),
            }
        }

        #[doc(hidden)]
        static __VADF_PLUGIN_HEADER: $crate::abi::PluginHeader = $crate::abi::PluginHeader {
            magic: $crate::abi::PLUGIN_MAGIC,
            header_version: $crate::abi::HEADER_VERSION,
            plugin_name: $crate::abi::FfiStr::new($name),
            api_version: $crate::abi::FfiStr::new($crate::abi::API_VERSION),
            api_fingerprint: $crate::abi::FfiStr::new($crate::abi::API_FINGERPRINT),
            rustc_version: $crate::abi::FfiStr::new($crate::abi::RUSTC_VERSION),
            tch_version: $crate::abi::FfiStr::new($crate::abi::TCH_VERSION),
            torch_version: $crate::abi::FfiStr::new($crate::abi::TORCH_VERSION),
            target: $crate::abi::FfiStr::new($crate::abi::TARGET),
            register: __vadf_register,
        };

        /// The plugin's entry point, read by the vadf host.
        #[no_mangle]
        pub extern "C" fn vadf_plugin_entry_v1() -> *const $crate::abi::PluginHeader {
            &__VADF_PLUGIN_HEADER
        }
    };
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
}
