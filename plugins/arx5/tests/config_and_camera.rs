//! Registration, config validation and the replay camera.
mod common;

use std::path::Path;

use vadf_api::testing::fixtures;
use vadf_api::{BuildContext, PluginKind, Registry, RobotIo};
use vadf_arx5::camera::{CameraSource, ReplaySource};
use vadf_arx5::{Arx5Params, Arx5Robot};

fn ctx(reg: &Registry) -> BuildContext<'_> {
    fixtures::context(reg, fixtures::dims(7, 7, 16))
        .with_file("robot.toml")
        .with_key("robot")
}

fn table(s: &str) -> vadf_api::toml::Table {
    vadf_api::toml::from_str(s).unwrap()
}

#[test]
fn registered_and_validated() {
    let reg = Registry::with_builtins().unwrap();
    assert!(reg.names(PluginKind::RobotIo).contains(&"arx5"));
    let c = ctx(&reg);
    reg.validate(
        &c,
        PluginKind::RobotIo,
        &table("kind = \"arx5\"\ncontrol_hz = 20.0"),
    )
    .unwrap();
    let cases = [
        ("kind = \"arx5\"\ncontrol_hz = 20.0\nwatchdog = 5", "robot.watchdog", "unknown field"),
        ("kind = \"arx5\"\nwatchdog_ms = 500.0", "robot.watchdog_ms", "10 ..= 200"),
        ("kind = \"arx5\"\ncontrol_hz = 0.0", "robot.control_hz", "out of range"),
        ("kind = \"arx5\"\nbackend = \"real\"", "robot.backend", "sim"),
        ("kind = \"arx5\"\naction_mode = \"torque\"", "robot.action_mode", "cartesian"),
        ("kind = \"arx5\"\nconnect = \"localhost\"", "robot.connect", "IP:PORT"),
        (
            "kind = \"arx5\"\nbackend = \"hardware\"\nsim_initial_joint_pos = [0.0]",
            "robot.sim_initial_joint_pos",
            "only applies",
        ),
        ("kind = \"arx5\"\n[camera]\nkind = \"replay\"", "robot.camera.path", "needs `path`"),
        (
            "kind = \"arx5\"\n[camera]\nkind = \"v4l2\"\nfourcc = \"H264\"",
            "robot.camera.fourcc",
            "YUYV, MJPG",
        ),
        (
            "kind = \"arx5\"\nworkspace_low = [1.0, 0, 0, 0, 0, 0]\nworkspace_high = [0.5, 1, 1, 1, 1, 1]",
            "robot.workspace_low",
            "must be below",
        ),
        (
            "kind = \"arx5\"\nworkspace_high = [nan, 1, 1, 1, 1, 1]",
            "robot.workspace_high",
            "workspace_high[0] is NaN",
        ),
        (
            "kind = \"arx5\"\nworkspace_low = [0, -inf, 0, 0, 0, 0]",
            "robot.workspace_low",
            "workspace_low[1] is -inf",
        ),
        (
            "kind = \"arx5\"\njoint_pos_min = [0, 0, nan, 0, 0, 0]",
            "robot.joint_pos_min",
            "joint_pos_min[2] is NaN",
        ),
        (
            "kind = \"arx5\"\njoint_pos_min = [0.5, 0]\njoint_pos_max = [0.4, 1]",
            "robot.joint_pos_min",
            "joint_pos_min[0] = 0.5 must be below joint_pos_max[0] = 0.4",
        ),
        (
            "kind = \"arx5\"\nsim_initial_joint_pos = [inf, 0, 0, 0, 0, 0]",
            "robot.sim_initial_joint_pos",
            "is inf",
        ),
        ("kind = \"arx5\"\ncan_interface = \"../can0\"", "robot.can_interface", "not an interface name"),
        (
            "kind = \"arx5\"\nconnect = \"10.0.0.5:5555\"\ntoken_file = \"t\"",
            "robot.connect",
            "allow_remote = true",
        ),
        ("kind = \"arx5\"\nconnect = \"127.0.0.1:5555\"", "robot.token_file", "session token"),
        ("kind = \"arx5\"\ntoken_file = \"t\"", "robot.token_file", "only applies with `connect`"),
        ("kind = \"arx5\"\nallow_remote = true", "robot.allow_remote", "only applies with `connect`"),
        (
            "kind = \"arx5\"\nconnect = \"127.0.0.1:5555\"\ntoken_file = \"t\"\nlock_dir = \"l\"",
            "robot.lock_dir",
            "not with `connect`",
        ),
    ];
    for (t, key, msg) in cases {
        let e = reg
            .validate(&c, PluginKind::RobotIo, &table(t))
            .unwrap_err()
            .to_string();
        assert!(e.contains(key) && e.contains(msg), "{t}\n=> {e}");
        assert!(e.contains("robot.toml"), "{e}");
    }
    // A remote sidecar is allowed when asked for.
    reg.validate(
        &c,
        PluginKind::RobotIo,
        &table(
            "kind = \"arx5\"\nconnect = \"10.0.0.5:5555\"\ntoken_file = \"t\"\nallow_remote = true",
        ),
    )
    .unwrap();
}

#[cfg(not(feature = "v4l2"))]
#[test]
fn v4l2_without_the_feature_says_how_to_get_it() {
    let reg = Registry::with_builtins().unwrap();
    let e = reg
        .validate(
            &ctx(&reg),
            PluginKind::RobotIo,
            &table("kind = \"arx5\"\n[camera]\nkind = \"v4l2\""),
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("--features vadf-arx5/v4l2"), "{e}");
}

fn write_frames(dir: &Path, colours: &[[u8; 3]]) {
    for (i, c) in colours.iter().enumerate() {
        let img = image::RgbImage::from_pixel(4, 3, image::Rgb(*c));
        img.save(dir.join(format!("frame_{i:03}.png"))).unwrap();
    }
}

#[test]
fn replay_plays_frames_in_order_per_step() {
    let d = tempfile::tempdir().unwrap();
    write_frames(d.path(), &[[255, 0, 0], [0, 255, 0], [0, 0, 255]]);
    std::fs::write(d.path().join("notes.txt"), "not a frame").unwrap();
    let mut looped = ReplaySource::open(d.path(), true).unwrap();
    assert_eq!(looped.len(), 3);
    assert_eq!(looped.size(), [3, 4]);
    let first = |f: vadf_api::RgbFrame| [f.data[0], f.data[1], f.data[2]];
    assert_eq!(first(looped.frame(0).unwrap()), [255, 0, 0]);
    assert_eq!(first(looped.frame(2).unwrap()), [0, 0, 255]);
    assert_eq!(first(looped.frame(4).unwrap()), [0, 255, 0]);
    let mut held = ReplaySource::open(d.path(), false).unwrap();
    assert_eq!(first(held.frame(10).unwrap()), [0, 0, 255]);

    // Mixed sizes are an error naming the file.
    let img = image::RgbImage::from_pixel(5, 3, image::Rgb([1, 1, 1]));
    img.save(d.path().join("frame_003.png")).unwrap();
    let mut bad = ReplaySource::open(d.path(), false).unwrap();
    let e = bad.frame(3).unwrap_err().to_string();
    assert!(
        e.contains("frame_003.png") && e.contains("5x3") && e.contains("4x3"),
        "{e}"
    );

    let empty = tempfile::tempdir().unwrap();
    let e = ReplaySource::open(empty.path(), true)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no .png/.jpg/.jpeg frames"), "{e}");
    let e = ReplaySource::open(&empty.path().join("missing"), true)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no such file or folder"), "{e}");
}

#[test]
fn the_robot_serves_replayed_frames_in_step() {
    let d = tempfile::tempdir().unwrap();
    write_frames(d.path(), &[[10, 0, 0], [20, 0, 0], [30, 0, 0]]);
    let cfg = format!(
        "{}control_hz = 50.0\n[camera]\nkind = \"replay\"\npath = \"{}\"",
        common::on("c-replay"),
        d.path().display()
    );
    let p: Arx5Params = vadf_api::toml::from_str(&cfg).unwrap();
    let mut r = Arx5Robot::start(p, Path::new(".")).unwrap();
    assert_eq!(r.spec().frame_size, Some([3, 4]));
    let obs = r.reset(0).unwrap();
    assert_eq!(obs.image.as_ref().unwrap().data[0], 10);
    let out = r.act(&[0.0; 7]).unwrap();
    assert_eq!(out.observation.image.as_ref().unwrap().data[0], 20);
    let out = r.act(&[0.0; 7]).unwrap();
    assert_eq!(out.observation.image.as_ref().unwrap().data[0], 30);
    // Without a camera there is no frame.
    let mut plain = common::start("c-plain", "");
    assert_eq!(plain.spec().frame_size, None);
    assert_eq!(plain.reset(0).unwrap().image, None);
}

#[test]
fn resized_frames_have_the_size_the_policy_asks_for() {
    let d = tempfile::tempdir().unwrap();
    write_frames(d.path(), &[[200, 10, 0], [0, 90, 40]]);
    let cfg = format!(
        "{}control_hz = 50.0\n[camera]\nkind = \"replay\"\npath = \"{}\"\nresize = [8, 16]",
        common::on("c-resize"),
        d.path().display()
    );
    let p: Arx5Params = vadf_api::toml::from_str(&cfg).unwrap();
    let mut r = Arx5Robot::start(p, Path::new(".")).unwrap();
    assert_eq!(r.spec().frame_size, Some([8, 16]));
    let f = r.reset(0).unwrap().image.unwrap();
    assert_eq!((f.height, f.width, f.data.len()), (8, 16, 8 * 16 * 3));
    // a uniform frame stays that colour
    assert!(
        f.data.chunks(3).all(|px| px == [200, 10, 0]),
        "{:?}",
        &f.data[..6]
    );
    let bad = format!(
        "{}[camera]\nkind = \"replay\"\npath = \"x\"\nresize = [4, 16]",
        common::on("c-resize-bad")
    );
    let p: Arx5Params = vadf_api::toml::from_str(&bad).unwrap();
    let e = Arx5Robot::start(p, Path::new("."))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("camera.resize") && e.contains("8 ..= 4096"),
        "{e}"
    );
}
