//! `dp-unet`, built from TOML with tiny dims, against the denoiser suite.
use vadf_api::testing::{conformance::denoiser, fixtures};
use vadf_api::Registry;
// linked, so its plugin is registered
use vadf_dp_unet as _;

#[test]
fn dp_unet_conforms() {
    tch::set_num_threads(1);
    let reg = Registry::with_builtins().unwrap();
    let dims = fixtures::dims(3, 2, 8);
    let ctx = fixtures::context(&reg, dims.clone()).with_seed(4);
    let table = "kind = \"dp-unet\"\ndiffusion_step_embed_dim = 16\ndown_dims = [16, 32]"
        .parse()
        .unwrap();
    denoiser::assert_conforms(&dims, || reg.build_denoiser(&ctx, &table));
}

#[test]
fn dp_unet_with_either_image_encoder_conforms() {
    tch::set_num_threads(1);
    let reg = Registry::with_builtins().unwrap();
    let dims = vadf_api::PolicyDims {
        image_size: Some([40, 40]),
        ..fixtures::dims(3, 2, 8)
    };
    let ctx = fixtures::context(&reg, dims.clone()).with_seed(4);
    for encoder in [
        "kind = \"dp\"\nwidth = 16\ncrop = [36, 36]",
        "kind = \"lerobot\"\nwidth = 16\ncrop = [36, 36]\nkeypoints = 4",
    ] {
        let table = format!(
            "kind = \"dp-unet\"\ndiffusion_step_embed_dim = 16\ndown_dims = [16, 32]\n\
             [image_encoder]\n{encoder}"
        )
        .parse()
        .unwrap();
        denoiser::assert_conforms(&dims, || reg.build_denoiser(&ctx, &table));
    }
}
