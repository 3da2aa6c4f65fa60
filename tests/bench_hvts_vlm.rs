//! The closed-loop VLM benchmark end to end on a tiny policy, against the
//! VLM server double on the OpenAI wire format: an exact VLM's beliefs
//! track the simulator's stages better than an always-wrong one's, a
//! blocking VLM's delay lands in the control thread's oracle column and a
//! non-blocking one's does not.
use vadf::bench::hvts_vlm::{self, Setting, VlmBenchOptions};
use vadf_test_double::{VlmTestDouble, Wire};

// Registers the `test-mlp` backbone.
mod train_support;

#[path = "../benches/support/endpoint.rs"]
mod endpoint;

const CONFIG: &str = r#"
name = "bench-hvts-vlm-tiny"
seed = 3

[policy]
state_dim = 6
action_dim = 2
horizon = 8
n_obs_steps = 2
n_action_steps = 4

[backbone]
kind = "test-mlp"
hidden = 32

[noise]
kind = "ddpm"
num_train_timesteps = 60

[dataset]
kind = "sim-expert"
task = "push"
episodes = 4

[robot]
kind = "sim"
task = "push"
max_steps = 40

[train]
steps = 10
batch_size = 8
warmup_steps = 2
val_ratio = 0.0
log_every = 5

[scheduler]
kind = "hvts"
table = "schedule.toml"
task = "push the block to the goal"
n_stages = 4
every_m = 2
# Checked for the trajectory oracle; the benchmark lifts it for blocking VLMs.
blocking = true
control_hz = 10.0
deadline_ms = 100
ranges = { n_action_steps = [4, 7], n_denoise_steps = [20, 40] }

[scheduler.oracle]
kind = "trajectory"
keypoints = { pusher = [0, 1], puck = [2, 3], goal = [4, 5] }
features = ["speed(puck)", "dist(puck, goal)"]
position_dims = [0, 1]
smooth = 3
stage_names = ["approach", "push", "align", "retract"]

[eval]
episodes = 3

[[eval.variants]]
label = "DDPM-50"
noise = { timestep_spacing = "trailing" }
scheduler = { kind = "fixed", n_action_steps = 4, n_denoise_steps = 50 }

[[eval.variants]]
label = "DDPM + HVTS"
noise = { timestep_spacing = "trailing" }
"#;

#[test]
fn the_vlm_oracle_in_closed_loop_is_scored_against_the_sims_stages() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, CONFIG).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let ck = vadf_runtime::train::train(&comp, &tmp.path().join("run"), None)
        .unwrap()
        .last_checkpoint
        .unwrap();
    let double = endpoint::Double(VlmTestDouble::start(Wire::OpenAi));
    let s = |delay_s, accuracy, blocking| Setting {
        delay_s,
        accuracy,
        blocking,
    };
    let opts = VlmBenchOptions {
        episodes: 3,
        blocking_episodes: 2,
        settings: vec![s(0.3, 1.0, false), s(0.3, 0.0, false), s(0.05, 1.0, true)],
    };
    let out = tmp.path().join("bench");
    let allow = vadf_runtime::AllowList::none();
    let b = hvts_vlm::bench_vlm(&file, &ck, &opts, &out, &allow, &double).unwrap();
    assert!(double.0.received() > 10, "{} requests", double.0.received());
    let labels: Vec<_> = b.reference.iter().map(|r| r.label.as_str()).collect();
    assert_eq!(labels, ["DDPM-50", "DDPM + HVTS"]);
    let [exact, wrong, blocking] = &b.rows[..] else {
        panic!("{:?}", b.rows)
    };
    assert!(
        exact.stage_accuracy > wrong.stage_accuracy,
        "exact {} vs always wrong {}",
        exact.stage_accuracy,
        wrong.stage_accuracy
    );
    assert_eq!((exact.row.episodes, blocking.row.episodes), (3, 2));
    // Classified every 2 steps, each stalling 50 ms: well over 40 ms per chunk.
    assert!(
        blocking.row.scheduler_ms.mean > 40.0 && !blocking.stall_free,
        "{:?}",
        blocking.row
    );
    assert!(
        exact.row.scheduler_ms.mean * 10.0 < blocking.row.scheduler_ms.mean,
        "non-blocking {} ms vs blocking {} ms per chunk",
        exact.row.scheduler_ms.mean,
        blocking.row.scheduler_ms.mean
    );
    let md = std::fs::read_to_string(out.join("bench-hvts-vlm.md")).unwrap();
    assert!(
        md.contains("| VLM 0.05 s, p = 1, blocking | 2 |") && md.contains("**no**"),
        "{md}"
    );
}
