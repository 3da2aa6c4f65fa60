//! The registered plugins, built from TOML as the runtime does.

use vadf_api::testing::fixtures;
use vadf_api::{BuildContext, PluginKind, Registry};

fn ctx<'a>(registry: &'a Registry, key: &str) -> BuildContext<'a> {
    fixtures::context(registry, fixtures::dims(8, 3, 16))
        .with_file("run.toml")
        .with_key(key)
        .with_seed(7)
}

fn table(s: &str) -> vadf_api::toml::Table {
    s.parse().unwrap()
}

#[test]
fn sim_robot_builds_and_steps() {
    // Keep the crate linked so its registrations are visible.
    let _ = vadf_sim::TaskKind::ALL;
    let r = Registry::with_builtins().unwrap();
    assert!(r.names(PluginKind::RobotIo).contains(&"sim"));
    let c = ctx(&r, "robot");
    let t = table("kind = \"sim\"\ntask = \"pick-place\"\nimage_size = [64, 80]\nmax_steps = 120\non_bad_action = \"clip\"");
    r.validate(&c, PluginKind::RobotIo, &t).unwrap();
    let mut robot = r.build_robot(&c, &t).unwrap();
    assert_eq!(robot.spec().max_steps, 120);
    assert_eq!(robot.spec().frame_size, Some([64, 80]));
    // Clip mode from the config.
    assert!(robot.act(&[2.0, 0.5, 0.0]).is_ok());
}

#[test]
fn sim_robot_config_errors_name_the_key() {
    let r = Registry::with_builtins().unwrap();
    let c = ctx(&r, "robot");
    let err = r
        .validate(
            &c,
            PluginKind::RobotIo,
            &table("kind = \"sim\"\ntask = \"lift\""),
        )
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("robot.task") && err.contains("pick-place") && err.contains("push"),
        "{err}"
    );
    let err = r
        .validate(
            &c,
            PluginKind::RobotIo,
            &table("kind = \"sim\"\ntask = \"push\"\nimage_sise = 64"),
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("image_sise"), "{err}");
    let err = r
        .validate(
            &c,
            PluginKind::RobotIo,
            &table("kind = \"sim\"\ntask = \"push\"\non_bad_action = \"ignore\""),
        )
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("on_bad_action") && err.contains("clip"),
        "{err}"
    );
    let err = r
        .validate(
            &c,
            PluginKind::RobotIo,
            &table("kind = \"sim\"\ntask = \"push\"\nimage_size = 4"),
        )
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("robot.image_size") && err.contains("8 ..= 2048"),
        "{err}"
    );
}

#[test]
fn sim_expert_dataset_generates_demos_in_memory() {
    let r = Registry::with_builtins().unwrap();
    let c = ctx(&r, "dataset");
    let t = table("kind = \"sim-expert\"\ntask = \"pick-place\"\nepisodes = 4\nseed = 100\nwith_frames = true\nimage_size = 32");
    r.validate(&c, PluginKind::Dataset, &t).unwrap();
    let ds = r.build_dataset(&c, &t).unwrap();
    assert!(ds.describe().contains("4 pick-place demos from seed 100"));
    let b = ds.load().unwrap();
    b.validate().unwrap();
    assert_eq!((b.n_episodes(), b.state_dim, b.action_dim), (4, 8, 3));
    let f = b.frames.as_ref().unwrap();
    assert_eq!((f[0].width, f[0].height), (32, 32));
    let demo = ds.demo(&b, 1);
    assert_eq!(demo.states.len(), b.episode_range(1).len());
    assert_eq!(demo.frames.len(), demo.states.len());
    // Same as the library call.
    let lib = vadf_sim::generate_demos(&vadf_sim::DemoOptions {
        with_frames: true,
        sim: vadf_sim::SimConfig {
            image_size: vadf_sim::ImageSize {
                height: 32,
                width: 32,
            },
            ..vadf_sim::SimConfig::new(vadf_sim::TaskKind::PickPlace)
        },
        ..vadf_sim::DemoOptions::new(vadf_sim::TaskKind::PickPlace, 4, 100)
    })
    .unwrap();
    assert_eq!(lib.buffer, b);
    // Seed defaults to the run seed.
    let t2 = table("kind = \"sim-expert\"\ntask = \"push\"\nepisodes = 2");
    let d2 = r.build_dataset(&c, &t2).unwrap();
    assert!(d2.describe().contains("from seed 7"));
    let err = r
        .validate(
            &c,
            PluginKind::Dataset,
            &table("kind = \"sim-expert\"\ntask = \"push\"\nepisodes = 0"),
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("dataset.episodes"), "{err}");
}
