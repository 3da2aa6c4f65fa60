//! A run config (TOML) composed and checked as `vadf validate` does it, with
//! every built-in plugin linked: TOML parsing, the top-level schema, every
//! component's kind and parameters, the cross-checks between them. It must
//! end in a list of checked parts or a `RuntimeError` naming the key, never
//! a panic. (Validation loads no library and builds nothing heavy.)
#![no_main]
use std::path::Path;
use std::sync::Once;

use libfuzzer_sys::fuzz_target;
use vadf::Composition;

fuzz_target!(|data: &[u8]| {
    vadf_fuzz::caught_panics_are_errors();
    static LINKED: Once = Once::new();
    LINKED.call_once(|| {
        // A target that composed nothing would fuzz only the TOML parser:
        // the demo's config must validate with the plugins linked here.
        let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/configs/demo.toml");
        let c = Composition::load(&demo).expect("the demo config parses");
        c.validate()
            .expect("the demo config validates: are the plugins linked?");
    });
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // Relative paths in the config resolve against a scratch folder.
    let file = vadf_fuzz::scratch("composition").join("fuzz.toml");
    if let Ok(c) = Composition::from_str(&file, text) {
        let _ = c.validate();
    }
});
