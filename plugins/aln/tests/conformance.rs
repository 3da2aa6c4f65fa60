//! Every timestep and episode sampler of the crate, built from TOML, against
//! the conformance suites.
use vadf_api::testing::conformance::{episode_sampler, timestep_sampler};
use vadf_api::testing::fixtures;
use vadf_api::Registry;
// linked, so its plugins are registered
use vadf_aln as _;

fn timestep_conforms(k: usize, src: &str) {
    tch::set_num_threads(1);
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(2, 2, 16)).with_seed(3);
    let table = src.parse().unwrap();
    timestep_sampler::assert_conforms(k, || reg.build_timestep_sampler(&ctx, &table));
}

fn episode_conforms(src: &str) {
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(2, 2, 16));
    let table = src.parse().unwrap();
    episode_sampler::assert_conforms(|| reg.build_episode_sampler(&ctx, &table));
}

#[test]
fn uniform_timesteps_conform() {
    timestep_conforms(100, "kind = \"uniform\"");
}

#[test]
fn importance_conforms() {
    timestep_conforms(100, "kind = \"importance\"");
    timestep_conforms(
        16,
        "kind = \"importance\"\nnum_train_timesteps = 16\nbeta_schedule = \"linear\"\ndebias = true",
    );
}

#[test]
fn aln_conforms() {
    // warm-up of 2 steps: the suite's later draws come from the learned π
    timestep_conforms(
        20,
        "kind = \"aln\"\nnum_train_timesteps = 20\nembed_dim = 8\nhidden = 16\nwarmup_steps = 2\ndebias = true",
    );
}

#[test]
fn aln_options_conform() {
    // per_timestep keeps running statistics that the round trip must restore
    timestep_conforms(
        20,
        "kind = \"aln\"\nnum_train_timesteps = 20\nembed_dim = 8\nhidden = 16\nwarmup_steps = 2\nreduction = \"sum\"\nreward = \"per_timestep\"\nreward_momentum = 0.5",
    );
}

#[test]
fn min_snr_conforms() {
    timestep_conforms(100, "kind = \"min-snr\"");
    timestep_conforms(
        16,
        "kind = \"min-snr\"\nnum_train_timesteps = 16\nbeta_schedule = \"linear\"\ngamma = 1.0\nprediction_type = \"sample\"",
    );
}

#[test]
fn kim_conforms() {
    timestep_conforms(100, "kind = \"kim\"");
    timestep_conforms(
        7,
        "kind = \"kim\"\nnum_train_timesteps = 7\nbins = 3\nmomentum = 0.5",
    );
}

#[test]
fn uniform_episodes_conform() {
    episode_conforms("kind = \"uniform\"");
}

#[test]
fn aln_reweight_conforms() {
    episode_conforms("kind = \"aln-reweight\"");
    episode_conforms("kind = \"aln-reweight\"\nby_windows = false\nalpha_max = 0.5");
    episode_conforms("kind = \"aln-reweight\"\nreward = \"log_zscore\"");
    // the suite's timesteps lie in 0..10
    episode_conforms(
        "kind = \"aln-reweight\"\nreward = \"per_timestep\"\nnum_train_timesteps = 10\nreward_momentum = 0.5",
    );
}
