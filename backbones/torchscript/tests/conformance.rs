//! `torchscript`, on the PyTorch fixtures (tools/make_torchscript_fixture.py),
//! with and without an obs encoder, against the denoiser suite.
use std::path::PathBuf;

use vadf_api::testing::{conformance::denoiser, fixtures};
use vadf_api::Registry;
// linked, so its plugin is registered
use vadf_torchscript as _;

#[test]
fn torchscript_conforms() {
    tch::set_num_threads(1);
    let reg = Registry::with_builtins().unwrap();
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/torchscript");
    // the fixtures' dims: horizon 4, action 2, 2 obs steps of 3
    let dims = fixtures::dims(3, 2, 4);
    let ctx = fixtures::context(&reg, dims.clone()).with_file(dir.join("config.toml"));
    for src in [
        "path = \"eps_mlp.pt\"",
        "path = \"eps_mlp_enc.pt\"\nobs_encoder = \"obs_encoder.pt\"",
    ] {
        let table = format!("kind = \"torchscript\"\n{src}").parse().unwrap();
        denoiser::assert_conforms(&dims, || reg.build_denoiser(&ctx, &table));
    }
}
