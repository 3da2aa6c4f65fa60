//! `vadf bench pipeline` end to end on a tiny policy: both rollouts run the
//! same seeds on paced robots, every step lasts its period, the robot's
//! waits and actions are logged, and the verdict is the three criteria.
mod train_support;

use vadf::bench::pipeline::{bench_pipeline, PipelineBenchOptions};

const CONFIG: &str = r#"
name = "bench-pipeline-tiny"
seed = 5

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
num_train_timesteps = 40

[dataset]
kind = "sim-expert"
task = "push"
episodes = 4

[robot]
kind = "sim"
task = "push"
max_steps = 16

[train]
steps = 10
batch_size = 8
warmup_steps = 2
val_ratio = 0.0
log_every = 5

[scheduler]
kind = "fixed"
n_action_steps = 4
n_denoise_steps = 10

[eval]
episodes = 3
workers = 2

[[eval.variants]]
label = "fixed-10"

[[eval.variants]]
label = "fixed-20"
scheduler = { n_denoise_steps = 20 }
"#;

#[test]
fn both_rollouts_run_paced_on_the_same_seeds_and_are_judged() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, CONFIG).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let ck = vadf_runtime::train::train(&comp, &tmp.path().join("run"), None)
        .unwrap()
        .last_checkpoint
        .unwrap();
    let allow = vadf_runtime::AllowList::none();
    let out = tmp.path().join("bench");
    let period_ms = 3.0;
    let opts = PipelineBenchOptions {
        episodes: 3,
        variants: vec!["fixed-20".into()],
        lead_steps: Some(2),
        blend_steps: None,
        period_ms: Some(period_ms),
    };
    let b = bench_pipeline(&file, &ck, &opts, &out, &allow).unwrap();
    assert_eq!((b.pipeline.lead_steps, b.pipeline.blend_steps), (2, 2));
    assert_eq!(b.verdicts.len(), 1, "only the chosen variant");
    let v = &b.verdicts[0];
    assert_eq!(v.variant, "fixed-20");
    for r in [&v.sequential, &v.pipelined] {
        assert_eq!(r.episodes, 3);
        assert!(r.success_ci[0] <= r.success() && r.success() <= r.success_ci[1]);
        // 16 steps of at least 3 ms each (the last step's end is counted).
        assert!(r.episode_s.mean >= 16.0 * period_ms / 1e3, "{r:?}");
        assert!(r.max_step_in_chunk > 0.0, "{r:?}");
    }
    // Sequentially the robot waits out every chunk's inference.
    assert!(v.sequential.wait_ms.mean > 0.0, "{:?}", v.sequential);
    assert!(v.jump_ratio.is_finite(), "{v:?}");
    assert_eq!(v.smooth, v.jump_ratio_ci[0] <= 1.0, "{v:?}");
    assert_eq!(v.met, v.wait_hidden && v.as_successful && v.smooth, "{v:?}");
    let md = std::fs::read_to_string(out.join("bench-pipeline.md")).unwrap();
    assert!(
        md.contains("| fixed-20 | sequential |") && md.contains("pipelined (lead 2, blend 2)"),
        "{md}"
    );
    assert!(out.join("bench-pipeline.json").is_file());

    let bad = PipelineBenchOptions {
        variants: vec!["nope".into()],
        ..opts.clone()
    };
    let e = bench_pipeline(&file, &ck, &bad, &out, &allow)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no variant labelled `nope`") && e.contains("fixed-10"),
        "{e}"
    );
    let bad = PipelineBenchOptions {
        lead_steps: Some(8),
        ..opts
    };
    let e = bench_pipeline(&file, &ck, &bad, &out, &allow)
        .unwrap_err()
        .to_string();
    assert!(e.contains("lead_steps"), "{e}");
}
