//! A plugin library with a header whose fields the build can override:
//! `TAMPER_MAGIC` (any value: wrong magic), `TAMPER_HEADER_VERSION`,
//! `TAMPER_API_VERSION`, `TAMPER_RUSTC`, `TAMPER_TCH`, `TAMPER_TORCH`,
//! `TAMPER_TARGET`, `TAMPER_PANIC` (register panics). Untampered, it loads
//! and registers one plugin. Used by the host's refusal tests only.
use vadf_api::abi::*;
use vadf_api::{Constructor, PluginEntry, Registrar};

const fn or(over: Option<&'static str>, default: &'static str) -> &'static str {
    match over {
        Some(s) => s,
        None => default,
    }
}

static HEADER: PluginHeader = PluginHeader {
    magic: if option_env!("TAMPER_MAGIC").is_some() {
        *b"NOTVADF!"
    } else {
        PLUGIN_MAGIC
    },
    header_version: if option_env!("TAMPER_HEADER_VERSION").is_some() {
        HEADER_VERSION + 1
    } else {
        HEADER_VERSION
    },
    plugin_name: FfiStr::new("tamper"),
    api_version: FfiStr::new(or(option_env!("TAMPER_API_VERSION"), API_VERSION)),
    api_fingerprint: FfiStr::new(API_FINGERPRINT),
    rustc_version: FfiStr::new(or(option_env!("TAMPER_RUSTC"), RUSTC_VERSION)),
    tch_version: FfiStr::new(or(option_env!("TAMPER_TCH"), TCH_VERSION)),
    torch_version: FfiStr::new(or(option_env!("TAMPER_TORCH"), TORCH_VERSION)),
    target: FfiStr::new(or(option_env!("TAMPER_TARGET"), TARGET)),
    register,
};

unsafe extern "C" fn register(registrar: *mut Registrar) -> FfiStr {
    // Like export_plugin!, catch panics here: they cannot unwind into the host.
    let r = &mut *registrar;
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| add(r))) {
        Ok(()) => FfiStr::null(),
        Err(p) => FfiStr::leak(vadf_api::error::panic_message(&*p)),
    }
}

fn add(r: &mut Registrar) {
    if option_env!("TAMPER_PANIC").is_some() {
        panic!("register panicked on purpose");
    }
    r.add(PluginEntry {
        name: "tamper-scheduler-test",
        description: "fixture plugin of the tamper tests",
        validate: |_, _| Ok(()),
        build: Constructor::Scheduler(|ctx, _| {
            Err(ctx.config_error("", "fixture plugin: not buildable"))
        }),
    });
}

/// Entry point.
#[cfg(not(feature = "no-entry"))]
#[no_mangle]
pub extern "C" fn vadf_plugin_entry_v1() -> *const PluginHeader {
    &HEADER
}

/// Keeps the header referenced when the entry symbol is left out.
#[cfg(feature = "no-entry")]
#[no_mangle]
pub extern "C" fn not_the_entry() -> *const PluginHeader {
    &HEADER
}
