//! The `arx5` robot on the sidecar's sim backend, built from TOML, in joint
//! mode and in Cartesian mode with a replay camera, against the robot suite.
mod common;

use vadf_api::testing::{conformance::robot, fixtures};
use vadf_api::Registry;
// linked, so its plugin is registered
use vadf_arx5 as _;

#[test]
fn arx5_sim_conforms() {
    let frames = tempfile::tempdir().unwrap();
    for (i, v) in [10u8, 20, 30].into_iter().enumerate() {
        let img = image::RgbImage::from_pixel(4, 3, image::Rgb([v, 0, 0]));
        img.save(frames.path().join(format!("frame_{i:03}.png")))
            .unwrap();
    }
    let reg = Registry::with_builtins().unwrap();
    let ctx = fixtures::context(&reg, fixtures::dims(7, 7, 16)).with_key("robot");
    for extra in [
        common::on("conf-joint"),
        format!(
            "{}action_mode = \"cartesian\"\n[camera]\nkind = \"replay\"\npath = {:?}",
            common::on("conf-cart"),
            frames.path().display().to_string()
        ),
    ] {
        let table = format!("kind = \"arx5\"\ncontrol_hz = 50.0\n{extra}")
            .parse()
            .unwrap();
        let mut r = reg.build_robot(&ctx, &table).unwrap();
        robot::assert_conforms(r.as_mut(), 0);
    }
}
