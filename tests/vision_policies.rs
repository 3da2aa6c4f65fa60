//! Policies that see, end to end on the sim: an image-conditioned DP-C
//! (frames rendered into the demos and into every observation, both
//! reference encoders) and DP3 on the sim's point clouds, each seeing only
//! the agent's own state (`state_indices`); the encoder trains with the
//! U-Net (its weights move) and the checkpoint runs closed loop. A robot
//! without frames is a clear error.
use std::path::Path;

const CONFIG: &str = r#"
name = "image-policy"
seed = 3

[policy]
state_dim = 4
state_indices = [0, 1, 2, 3]
action_dim = 3
horizon = 8
n_obs_steps = 2
n_action_steps = 4
POLICY

[backbone]
BACKBONE

[noise]
kind = "ddpm"
num_train_timesteps = 10

[dataset]
kind = "sim-expert"
task = "pick-place"
episodes = 2
DATASET

[robot]
kind = "sim"
task = "pick-place"
max_steps = 12
ROBOT

[train]
steps = 3
batch_size = 4
warmup_steps = 1
val_ratio = 0.0
log_every = 1

[scheduler]
kind = "fixed"
n_action_steps = 4
n_denoise_steps = 5

[eval]
episodes = 1
"#;

/// The run config with the sensing parts filled in.
struct Sensing<'a> {
    policy: &'a str,
    backbone: &'a str,
    dataset: &'a str,
    robot: &'a str,
}

/// An image DP-C with `encoder` (its `[backbone.image_encoder]` body); the
/// robot renders frames when `frames`.
fn image(encoder: &str, frames: bool) -> String {
    let backbone = format!(
        "kind = \"dp-unet\"\ndiffusion_step_embed_dim = 16\ndown_dims = [16, 32]\nn_groups = 4\n\
         [backbone.image_encoder]\n{encoder}"
    );
    sensing(&Sensing {
        policy: "image_size = [48, 48]",
        backbone: &backbone,
        dataset: "with_frames = true\nimage_size = 48",
        robot: if frames {
            "image_size = 48\nobs_image = true"
        } else {
            "image_size = 48"
        },
    })
}

fn sensing(s: &Sensing) -> String {
    CONFIG
        .replace("POLICY", s.policy)
        .replace("BACKBONE", s.backbone)
        .replace("DATASET", s.dataset)
        .replace("ROBOT", s.robot)
}

fn config(dir: &Path, text: &str) -> vadf::Composition {
    let file = dir.join("run.toml");
    std::fs::write(&file, text).unwrap();
    vadf::Composition::load(&file).unwrap()
}

fn encoder_tensors(file: &Path, prefix: &str) -> Vec<(String, tch::Tensor)> {
    let mut t: Vec<_> = vadf_runtime::checkpoint::read_tensors(file)
        .unwrap()
        .into_iter()
        .filter(|(n, _)| n.starts_with(prefix))
        .collect();
    t.sort_by(|a, b| a.0.cmp(&b.0));
    t
}

#[test]
fn image_policies_train_and_run_on_the_sims_frames() {
    tch::set_num_threads(1);
    for (text, prefix) in [
        (
            image("kind = \"dp\"\nwidth = 16\ncrop = [44, 44]", true),
            "obs_encoder.key_model_map.image.",
        ),
        (
            image(
                "kind = \"lerobot\"\nwidth = 16\ncrop = [44, 44]\nkeypoints = 8",
                true,
            ),
            "rgb_encoder.",
        ),
        (
            sensing(&Sensing {
                policy: "n_points = 64",
                backbone: "kind = \"dp3\"\nencoder_output_dim = 16\nstate_mlp_size = [16, 16]\n\
                           diffusion_step_embed_dim = 16\ndown_dims = [16, 32]",
                dataset: "points = 64",
                robot: "obs_points = 64",
            }),
            "obs_encoder.",
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let comp = config(tmp.path(), &text);
        let run = tmp.path().join("run");
        let s = vadf_runtime::train::train(&comp, &run, None).unwrap();
        let ck = s.last_checkpoint.unwrap();
        // the encoder is part of the model and learns with it
        let trained = encoder_tensors(&ck.join("model.safetensors"), prefix);
        assert!(trained.len() >= 10, "{prefix}: {} tensors", trained.len());
        let init = {
            let comp = config(tmp.path(), &text);
            let d = vadf::cli::inspect::param_count(&comp).unwrap();
            assert!(d.by_module.contains_key(prefix.split('.').next().unwrap()));
            let fresh = comp
                .registry
                .build_denoiser(
                    &comp.context("backbone").unwrap(),
                    comp.require("backbone", "test").unwrap(),
                )
                .unwrap();
            let mut v: Vec<_> = fresh
                .var_store()
                .variables()
                .into_iter()
                .filter(|(n, _)| n.starts_with(prefix))
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let moved = trained
            .iter()
            .zip(&init)
            .filter(|((a, x), (b, y))| {
                assert_eq!(a, b);
                (x - y).abs().max().double_value(&[]) > 0.0
            })
            .count();
        assert!(
            moved * 2 > trained.len(),
            "{prefix}: only {moved} of {} encoder tensors trained",
            trained.len()
        );
        let res = vadf_runtime::eval::evaluate(&comp, &ck, |_, _| {}).unwrap();
        let ep = &res[0].episodes[0];
        assert!(!ep.chunks.is_empty() && ep.steps > 0, "{prefix}: {ep:?}");
    }
}

#[test]
fn a_robot_without_frames_is_a_clear_error_for_an_image_policy() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let comp = config(tmp.path(), &image("kind = \"dp\"\nwidth = 16", false));
    let s = vadf_runtime::train::train(&comp, &tmp.path().join("run"), None).unwrap();
    let e =
        vadf_runtime::eval::evaluate(&comp, &s.last_checkpoint.unwrap(), |_, _| {}).unwrap_err();
    let msg = vadf::error_chain(&e);
    assert!(
        msg.contains("no image") && msg.contains("policy.image_size"),
        "{msg}"
    );
}

/// Demos of the ARX5's default joint layout (6 joints + gripper, actions
/// the same) near its home pose, with a 32x32 frame per step.
fn arx5_demos(path: &Path) {
    let (mut state, mut action, mut frames) = (Vec::new(), Vec::new(), Vec::new());
    for t in 0..20 {
        let v = 0.01 * (t as f32 * 0.7).sin();
        let row = [v, -v, v, 0.0, v, 0.0, 0.005 + v.abs() / 2.0];
        state.extend_from_slice(&row);
        action.extend_from_slice(&row);
        let shade = (t * 12) as u8;
        frames.push(vadf_api::RgbFrame::new(32, 32, vec![shade; 32 * 32 * 3]).unwrap());
    }
    let buffer = vadf_api::EpisodeBuffer {
        state_dim: 7,
        action_dim: 7,
        state,
        action,
        episode_ends: vec![10, 20],
        frames: Some(frames),
        ..Default::default()
    };
    vadf_data::write_replay_zarr(&buffer, path, &vadf_data::ReplayKeys::default()).unwrap();
}

#[test]
fn an_image_policy_runs_on_the_arx5_sim_backend_with_a_replay_camera() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for (i, c) in [[200u8, 30, 30], [30, 200, 30], [30, 30, 200]]
        .iter()
        .enumerate()
    {
        let img = image::RgbImage::from_pixel(40, 30, image::Rgb(*c));
        img.save(tmp.path().join(format!("frames/frame_{i:03}.png")))
            .unwrap();
    }
    arx5_demos(&tmp.path().join("demos.zarr"));
    let text = format!(
        r#"
name = "arx5-image"
seed = 1

[policy]
state_dim = 7
action_dim = 7
horizon = 8
n_obs_steps = 2
n_action_steps = 4
image_size = [32, 32]

[backbone]
kind = "dp-unet"
diffusion_step_embed_dim = 16
down_dims = [16, 32]
n_groups = 4

[backbone.image_encoder]
kind = "dp"
width = 16

[noise]
kind = "ddpm"
num_train_timesteps = 10

[dataset]
kind = "zarr"
path = "demos.zarr"
image_key = "img"

[robot]
kind = "arx5"
backend = "sim"
can_interface = "vision-arx5"
lock_dir = {lock:?}
control_hz = 50.0
max_steps = 6

[robot.camera]
kind = "replay"
path = "frames"
resize = [32, 32]

[scheduler]
kind = "fixed"
n_action_steps = 4
n_denoise_steps = 5

[train]
steps = 2
batch_size = 4
warmup_steps = 1
val_ratio = 0.0
log_every = 1

[eval]
episodes = 1
"#,
        lock = tmp.path()
    );
    let comp = config(tmp.path(), &text);
    let s = vadf_runtime::train::train(&comp, &tmp.path().join("run"), None).unwrap();
    let res = vadf_runtime::eval::evaluate(&comp, &s.last_checkpoint.unwrap(), |_, _| {}).unwrap();
    let ep = &res[0].episodes[0];
    // the arm never reports success: the episode runs to max_steps on camera frames
    assert_eq!(ep.steps, 6, "{ep:?}");
    assert!(!ep.chunks.is_empty());
}
