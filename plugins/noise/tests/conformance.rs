//! `ddpm` and `ddim`, built from TOML, against the noise-scheduler suite in
//! their default and other settings.
use vadf_api::testing::{conformance::noise_scheduler, fixtures};
use vadf_api::Registry;
// linked, so its plugins are registered
use vadf_noise as _;

fn conforms(src: &str) {
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(2, 2, 16));
    let table = src.parse().unwrap();
    let s = reg.build_noise_scheduler(&ctx, &table).unwrap();
    noise_scheduler::assert_conforms(s.as_ref());
}

#[test]
fn ddpm_conforms() {
    conforms("kind = \"ddpm\"");
    conforms(
        "kind = \"ddpm\"\nnum_train_timesteps = 20\nbeta_schedule = \"linear\"\n\
         timestep_spacing = \"trailing\"\nprediction_type = \"sample\"\nvariance_type = \"fixed_large\"",
    );
}

#[test]
fn ddim_conforms() {
    conforms("kind = \"ddim\"");
    conforms("kind = \"ddim\"\neta = 1.0\ntimestep_spacing = \"linspace\"\nclip_sample = false");
    conforms(
        "kind = \"ddim\"\nnum_train_timesteps = 7\nsteps_offset = 1\nset_alpha_to_one = false",
    );
}
