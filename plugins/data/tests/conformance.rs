//! `zarr` (directory and zip, with images) and `lerobot` (v2.1 and v3.0),
//! built from TOML on the fixtures of tools/make_data_fixtures.py, against
//! the dataset suite.
mod common;

use vadf_api::testing::{conformance::dataset, fixtures};
use vadf_api::Registry;
// linked, so its plugins are registered
use vadf_data as _;

fn conforms(src: &str) {
    let reg = Registry::with_builtins().unwrap();
    // paths resolve against the config file's folder; the file need not exist
    let ctx = fixtures::context(&reg, fixtures::dims(1, 2, 16))
        .with_file(common::fixtures().join("config.toml"));
    let table = format!("{src}\ncheck_dims = false").parse().unwrap();
    let d = reg.build_dataset(&ctx, &table).unwrap();
    dataset::assert_conforms(d.as_ref());
}

#[test]
fn zarr_conforms() {
    conforms(
        "kind = \"zarr\"\npath = \"replay.zarr\"\nobs_keys = [\"keypoint\", \"state[:2]\"]\nimage_key = \"img\"",
    );
    conforms("kind = \"zarr\"\npath = \"replay.zarr.zip\"\nobs_keys = [\"state\"]");
}

#[test]
fn lerobot_conforms() {
    for dir in ["lerobot_v21", "lerobot_v30"] {
        conforms(&format!(
            "kind = \"lerobot\"\npath = \"{dir}\"\n\
             state_keys = [\"observation.environment_state\", \"observation.state\"]"
        ));
    }
}
