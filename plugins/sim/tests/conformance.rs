//! The `sim` robot (both tasks, with image observations too) and the
//! `sim-expert` dataset, built from TOML, against the conformance suites.
use vadf_api::testing::conformance::{dataset, robot};
use vadf_api::testing::fixtures;
use vadf_api::Registry;
// linked, so its plugins are registered
use vadf_sim as _;

#[test]
fn sim_robot_conforms() {
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(8, 3, 16));
    for src in [
        "task = \"pick-place\"",
        "task = \"push\"\nobs_image = true\nimage_size = 32\non_bad_action = \"clip\"",
    ] {
        let table = format!("kind = \"sim\"\n{src}").parse().unwrap();
        let mut r = reg.build_robot(&ctx, &table).unwrap();
        robot::assert_conforms(r.as_mut(), 5);
    }
}

#[test]
fn sim_expert_dataset_conforms() {
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(8, 3, 16));
    for src in [
        "task = \"pick-place\"\nepisodes = 2",
        "task = \"push\"\nepisodes = 2\nwith_frames = true\nimage_size = 16\nrecovery = 0.5",
    ] {
        let table = format!("kind = \"sim-expert\"\n{src}").parse().unwrap();
        let d = reg.build_dataset(&ctx, &table).unwrap();
        dataset::assert_conforms(d.as_ref());
    }
}
