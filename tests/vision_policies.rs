//! An image-conditioned DP-C end to end on the sim: frames rendered into
//! the demos and into every observation, the encoder trained with the
//! U-Net (its weights move), the checkpoint evaluated closed loop, for both
//! reference encoders; and a robot without frames is a clear error.
use std::path::Path;

const CONFIG: &str = r#"
name = "image-policy"
seed = 3

[policy]
state_dim = 8
action_dim = 3
horizon = 8
n_obs_steps = 2
n_action_steps = 4
image_size = [48, 48]

[backbone]
kind = "dp-unet"
diffusion_step_embed_dim = 16
down_dims = [16, 32]
n_groups = 4

[backbone.image_encoder]
ENCODER

[noise]
kind = "ddpm"
num_train_timesteps = 10

[dataset]
kind = "sim-expert"
task = "pick-place"
episodes = 2
with_frames = true
image_size = 48

[robot]
kind = "sim"
task = "pick-place"
max_steps = 12
image_size = 48
OBS_IMAGE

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

fn config(dir: &Path, encoder: &str, obs_image: bool) -> vadf::Composition {
    let file = dir.join("run.toml");
    let text = CONFIG
        .replace("ENCODER", encoder)
        .replace("OBS_IMAGE", if obs_image { "obs_image = true" } else { "" });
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
    for (encoder, prefix) in [
        (
            "kind = \"dp\"\nwidth = 16\ncrop = [44, 44]",
            "obs_encoder.key_model_map.image.",
        ),
        (
            "kind = \"lerobot\"\nwidth = 16\ncrop = [44, 44]\nkeypoints = 8",
            "rgb_encoder.",
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let comp = config(tmp.path(), encoder, true);
        let run = tmp.path().join("run");
        let s = vadf_runtime::train::train(&comp, &run, None).unwrap();
        let ck = s.last_checkpoint.unwrap();
        // the encoder is part of the model and learns with it
        let trained = encoder_tensors(&ck.join("model.safetensors"), prefix);
        assert!(trained.len() > 40, "{prefix}: {} tensors", trained.len());
        let init = {
            let comp = config(tmp.path(), encoder, true);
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
    let comp = config(tmp.path(), "kind = \"dp\"\nwidth = 16", false);
    let s = vadf_runtime::train::train(&comp, &tmp.path().join("run"), None).unwrap();
    let e =
        vadf_runtime::eval::evaluate(&comp, &s.last_checkpoint.unwrap(), |_, _| {}).unwrap_err();
    let msg = vadf::error_chain(&e);
    assert!(
        msg.contains("no image") && msg.contains("policy.image_size"),
        "{msg}"
    );
}
