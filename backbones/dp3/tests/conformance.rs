//! `dp3`, built from TOML with tiny dims and clouds, against the denoiser suite.
use vadf_api::testing::{conformance::denoiser, fixtures};
use vadf_api::{PolicyDims, Registry};
// linked, so its plugin is registered
use vadf_dp3 as _;

#[test]
fn dp3_conforms() {
    tch::set_num_threads(1);
    let reg = Registry::with_builtins().unwrap();
    let dims = PolicyDims {
        n_points: Some(24),
        state_indices: None,
        ..fixtures::dims(4, 3, 4)
    };
    let ctx = fixtures::context(&reg, dims.clone()).with_seed(4);
    let table = "kind = \"dp3\"\nn_points = 16\nencoder_output_dim = 16\nstate_mlp_size = [8, 8]\n\
                 diffusion_step_embed_dim = 8\ndown_dims = [16, 32]"
        .parse()
        .unwrap();
    denoiser::assert_conforms(&dims, || reg.build_denoiser(&ctx, &table));
}
