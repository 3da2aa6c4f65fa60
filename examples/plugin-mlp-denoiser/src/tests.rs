//! The plugin against vadf-api's denoiser conformance suite, as a third
//! party runs it: a `cdylib` has no library for `tests/` to link, so the
//! suite runs in the crate's own unit tests, on what `register` registers.
use vadf_api::testing::{conformance::denoiser, fixtures};
use vadf_api::{Origin, Registrar, Registry};

#[test]
fn mlp_denoiser_conforms() {
    let mut registrar = Registrar::new();
    super::register(&mut registrar);
    let mut reg = Registry::empty();
    reg.add_library(registrar, Origin::Builtin).unwrap();
    let dims = fixtures::dims(3, 2, 4);
    let ctx = fixtures::context(&reg, dims.clone()).with_seed(5);
    let table = "kind = \"mlp-denoiser\"\nhidden = 16\nlayers = 1\ntime_embed_dim = 8"
        .parse()
        .unwrap();
    denoiser::assert_conforms(&dims, || reg.build_denoiser(&ctx, &table));
}
