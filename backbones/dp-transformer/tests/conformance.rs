//! `dp-transformer`, built from TOML with tiny dims and dropout on (so eval
//! and train modes differ), against the denoiser suite.
use vadf_api::testing::{conformance::denoiser, fixtures};
use vadf_api::Registry;
// linked, so its plugin is registered
use vadf_dp_transformer as _;

#[test]
fn dp_transformer_conforms() {
    tch::set_num_threads(1);
    let reg = Registry::with_builtins().unwrap();
    let dims = fixtures::dims(3, 2, 6);
    let ctx = fixtures::context(&reg, dims.clone()).with_seed(4);
    for extra in ["", "causal_attn = false\nn_cond_layers = 1"] {
        let table = format!(
            "kind = \"dp-transformer\"\nn_layer = 1\nn_head = 2\nn_emb = 16\n\
             p_drop_emb = 0.1\np_drop_attn = 0.1\n{extra}"
        )
        .parse()
        .unwrap();
        denoiser::assert_conforms(&dims, || reg.build_denoiser(&ctx, &table));
    }
}
