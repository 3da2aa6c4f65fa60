//! The robot surface: action checking, episode bookkeeping, observations, frames.
use vadf_api::RobotIo;
use vadf_sim::{render_step, ImageSize, OnBadAction, SimConfig, SimEnv, SimError, TaskKind};

fn env_with(task: TaskKind, f: impl FnOnce(&mut SimConfig)) -> SimEnv {
    let mut cfg = SimConfig::new(task);
    f(&mut cfg);
    SimEnv::new(cfg, 3).unwrap()
}

#[test]
fn spec_matches_the_task() {
    let e = env_with(TaskKind::PickPlace, |_| {});
    let s = e.spec();
    assert_eq!((s.state_dim, s.action_dim), (8, 3));
    assert_eq!(s.action_low, vec![0.0; 3]);
    assert_eq!(s.action_high, vec![1.0; 3]);
    assert_eq!(s.control_hz, 10.0);
    assert_eq!(s.max_steps, 300);
    assert_eq!(s.frame_size, Some([96, 96]));
    let p = env_with(TaskKind::Push, |c| c.max_steps = Some(50));
    assert_eq!(
        (p.spec().state_dim, p.spec().action_dim, p.spec().max_steps),
        (6, 2, 50)
    );
}

#[test]
fn out_of_range_is_rejected_naming_dimension_and_value() {
    let mut e = env_with(TaskKind::PickPlace, |_| {});
    let before = e.state();
    let err = e.act(&[0.5, 1.25, 0.0]).unwrap_err().to_string();
    assert!(
        err.contains("dimension 1") && err.contains("target_y"),
        "{err}"
    );
    assert!(
        err.contains("1.25") && err.contains("[0, 1]") && err.contains("clip"),
        "{err}"
    );
    assert_eq!(e.state(), before, "a rejected action changes nothing");
    assert_eq!(e.steps(), 0);
}

#[test]
fn nan_is_rejected_even_when_clipping() {
    for mode in [OnBadAction::Reject, OnBadAction::Clip] {
        let mut e = env_with(TaskKind::PickPlace, |c| c.on_bad_action = mode);
        match e.step(&[0.5, 0.5, f32::NAN]) {
            Err(SimError::NonFinite { dim: 2, .. }) => {}
            other => panic!("{mode:?}: {other:?}"),
        }
        let err = e.act(&[f32::INFINITY, 0.5, 0.0]).unwrap_err().to_string();
        assert!(err.contains("dimension 0") && err.contains("inf"), "{err}");
    }
}

#[test]
fn clip_mode_clips_to_the_limits() {
    let mut clipped = env_with(TaskKind::Push, |c| c.on_bad_action = OnBadAction::Clip);
    let mut exact = env_with(TaskKind::Push, |_| {});
    assert_eq!(clipped.check_action(&[-0.5, 1.5]).unwrap(), vec![0.0, 1.0]);
    let a = clipped.act(&[-0.5, 1.5]).unwrap();
    let b = exact.act(&[0.0, 1.0]).unwrap();
    assert_eq!(a, b);
}

#[test]
fn wrong_action_length_is_an_error() {
    let mut e = env_with(TaskKind::Push, |_| {});
    let err = e.act(&[0.5, 0.5, 1.0]).unwrap_err().to_string();
    assert!(err.contains("3 values") && err.contains("takes 2"), "{err}");
}

#[test]
fn episode_ends_at_the_step_limit_then_refuses_until_reset() {
    let mut e = env_with(TaskKind::PickPlace, |c| c.max_steps = Some(5));
    let s = e.state();
    for t in 0..5 {
        let out = e.act(&[s[0], s[1], 0.0]).unwrap();
        assert_eq!(out.done, t == 4);
        assert!(!out.success);
        assert_eq!(out.true_stage, Some(0));
    }
    let err = e.act(&[s[0], s[1], 0.0]).unwrap_err().to_string();
    assert!(err.contains("reset"), "{err}");
    let o = e.reset(3).unwrap();
    assert_eq!(o.state, s, "same seed, same initial state");
    assert!(e.act(&[s[0], s[1], 0.0]).is_ok());
    let o2 = e.reset(4).unwrap();
    assert_ne!(o2.state, s);
}

#[test]
fn observations_carry_frames_only_when_configured() {
    let mut plain = env_with(TaskKind::PickPlace, |_| {});
    assert!(plain.reset(3).unwrap().image.is_none());
    let f = plain.render();
    assert_eq!((f.width, f.height, f.data.len()), (96, 96, 96 * 96 * 3));
    let mut with = env_with(TaskKind::Push, |c| {
        c.obs_image = true;
        c.image_size = ImageSize {
            height: 48,
            width: 64,
        };
    });
    let img = with.reset(3).unwrap().image.unwrap();
    assert_eq!((img.width, img.height), (64, 48));
    let out = with.act(&[0.5, 0.5]).unwrap();
    assert!(out.observation.image.is_some());
}

fn pixel(f: &vadf_api::RgbFrame, x: f32, y: f32) -> [u8; 3] {
    let col = (x * f.width as f32) as usize;
    let row = ((1.0 - y) * f.height as f32) as usize;
    let i = (row * f.width as usize + col) * 3;
    [f.data[i], f.data[i + 1], f.data[i + 2]]
}

#[test]
fn frames_show_the_scene_and_the_gripper_state() {
    let mut e = env_with(TaskKind::PickPlace, |c| {
        c.image_size = ImageSize {
            height: 200,
            width: 200,
        }
    });
    let s = e.state();
    let f = e.render();
    assert_eq!(pixel(&f, s[4], s[5]), [235, 120, 30], "object is orange");
    assert_eq!(pixel(&f, s[6], s[7]), [120, 200, 120], "zone is green");
    assert_eq!(pixel(&f, 0.5, 0.5), [90, 90, 96], "wall is grey");
    let open = pixel(&f, s[0], s[1]);
    // Close the gripper where it is: its centre fills in.
    for _ in 0..5 {
        e.act(&[s[0], s[1], 1.0]).unwrap();
    }
    let closed = pixel(&e.render(), s[0], s[1]);
    assert_ne!(open, closed);
    assert!(closed[2] > closed[0], "closed gripper is blue: {closed:?}");
}

#[test]
fn render_step_redraws_a_buffer_step() {
    let d = vadf_sim::generate_demos(&vadf_sim::DemoOptions {
        with_frames: true,
        ..vadf_sim::DemoOptions::new(TaskKind::Push, 1, 5)
    })
    .unwrap();
    let frames = d.buffer.frames.as_ref().unwrap();
    assert_eq!(frames.len(), d.buffer.len());
    let t = d.buffer.len() / 2;
    let f = render_step(TaskKind::Push, &d.buffer, t, ImageSize::default()).unwrap();
    assert_eq!(&f, &frames[t]);
    let err = render_step(
        TaskKind::Push,
        &d.buffer,
        d.buffer.len(),
        ImageSize::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("out of range"), "{err}");
    let err = render_step(TaskKind::PickPlace, &d.buffer, 0, ImageSize::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("pick-place") && err.contains("8"), "{err}");
}

#[test]
fn bad_config_values_are_refused() {
    let mut cfg = SimConfig::new(TaskKind::Push);
    cfg.tolerance_scale = 0.0;
    assert!(SimEnv::new(cfg.clone(), 0)
        .unwrap_err()
        .to_string()
        .contains("tolerance_scale"));
    cfg.tolerance_scale = 1.0;
    cfg.max_steps = Some(0);
    assert!(SimEnv::new(cfg, 0)
        .unwrap_err()
        .to_string()
        .contains("max_steps"));
    let err = "lift".parse::<TaskKind>().unwrap_err().to_string();
    assert!(err.contains("pick-place, push"), "{err}");
}
