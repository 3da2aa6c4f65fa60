//! `vadf eval`'s episode workers and batches: the records do not depend on
//! how many workers ran the episodes or how many were denoised together,
//! and a bad `workers` or `batch` value is a config error.
mod train_support;

use vadf_runtime::rollout::EpisodeRecord;

const CONFIG: &str = r#"
name = "eval-workers"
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
num_train_timesteps = 20

[dataset]
kind = "sim-expert"
task = "push"
episodes = 3

[robot]
kind = "sim"
task = "push"
max_steps = 24

[train]
steps = 15
batch_size = 8
warmup_steps = 2
val_ratio = 0.0
log_every = 5

[eval]
episodes = 5
WORKERS

[[eval.variants]]
label = "ddim 3"
noise = { kind = "ddim", num_train_timesteps = 20 }
scheduler = { kind = "fixed", n_action_steps = 4, n_denoise_steps = 3 }

[[eval.variants]]
label = "ddpm 20"
scheduler = { kind = "fixed", n_action_steps = 3, n_denoise_steps = 20 }
"#;

/// Everything of a record but the wall-clock latencies.
fn strip(r: &EpisodeRecord) -> (u64, bool, usize, u32, Vec<(usize, usize, usize)>) {
    (
        r.seed,
        r.success,
        r.steps,
        r.max_reward.to_bits(),
        r.chunks
            .iter()
            .map(|c| (c.step, c.n_action_steps, c.n_denoise_steps))
            .collect(),
    )
}

/// The config written into `dir` (`[eval]` as the config has it) and the
/// checkpoint of its training, one libtorch thread.
fn trained(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    tch::set_num_threads(1);
    let file = dir.join("run.toml");
    std::fs::write(&file, CONFIG.replace("WORKERS", "")).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let ck = vadf_runtime::train::train(&comp, &dir.join("run"), None)
        .unwrap()
        .last_checkpoint
        .unwrap();
    (file, ck)
}

#[test]
fn episode_records_do_not_depend_on_the_number_of_workers() {
    let tmp = tempfile::tempdir().unwrap();
    let (file, ck) = trained(tmp.path());

    let mut runs = Vec::new();
    let settings = [
        "workers = 1",
        "workers = 2",
        "workers = 3",
        "batch = 2",
        "batch = 5\ngrouping = \"longest\"",
        "batch = 2\nworkers = 2",
    ];
    for setting in settings {
        std::fs::write(&file, CONFIG.replace("WORKERS", setting)).unwrap();
        let comp = vadf::Composition::load(&file).unwrap();
        let mut seen = Vec::new();
        let res = vadf_runtime::eval::evaluate(&comp, &ck, |label, r| {
            seen.push((label.to_string(), r.seed))
        })
        .unwrap();
        assert_eq!(seen.len(), 10, "every episode is reported once");
        assert_eq!(res.len(), 2);
        let seeds: Vec<u64> = res[0].episodes.iter().map(|r| r.seed).collect();
        assert_eq!(
            seeds,
            (100_000..100_005).collect::<Vec<_>>(),
            "records in seed order"
        );
        runs.push(
            res.iter()
                .map(|v| v.episodes.iter().map(strip).collect::<Vec<_>>())
                .collect::<Vec<_>>(),
        );
    }
    assert!(runs[0][0].iter().all(|r| !r.4.is_empty()));
    for (setting, run) in settings.iter().zip(&runs).skip(1) {
        assert_eq!(&runs[0], run, "1 worker vs {setting}");
    }
    // libtorch's thread count is restored afterwards.
    assert_eq!(tch::get_num_threads(), 1);
}

#[test]
fn zero_workers_is_a_config_error() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, CONFIG.replace("WORKERS", "workers = 0")).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let e = vadf_runtime::eval::eval_options(&comp)
        .unwrap_err()
        .to_string();
    assert!(e.contains("eval.workers") && e.contains("1 ..= 64"), "{e}");
    for (bad, want) in [
        ("batch = 0", "1 ..= 256"),
        ("batch = 2\ngrouping = \"widest\"", "grouping"),
        ("pipeline = { lead_steps = 0 }", "eval.pipeline"),
        ("pipeline = { lead_steps = 8 }", "1 ..< horizon (8)"),
        (
            "batch = 2\npipeline = { lead_steps = 2 }",
            "not with batch = 2",
        ),
        ("pipeline = { lead_steps = 2, blend = 1 }", "blend"),
        ("videos = 101", "eval.videos"),
    ] {
        std::fs::write(&file, CONFIG.replace("WORKERS", bad)).unwrap();
        let e = vadf::Composition::load(&file)
            .and_then(|c| vadf_runtime::eval::eval_options(&c))
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{bad}: {e}");
    }
}

/// `[eval] pipeline` on the sim: every chunk after the first was predicted
/// two steps early and skips those two actions; the records say so.
#[test]
fn a_pipelined_evaluation_runs_on_the_sim_and_records_the_hand_overs() {
    let tmp = tempfile::tempdir().unwrap();
    let (file, ck) = trained(tmp.path());
    std::fs::write(
        &file,
        CONFIG.replace(
            "WORKERS",
            "workers = 2\npipeline = { lead_steps = 2, blend_steps = 1 }",
        ),
    )
    .unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let res = vadf_runtime::eval::evaluate(&comp, &ck, |_, _| {}).unwrap();
    for v in &res {
        for r in &v.episodes {
            assert!(r.chunks.iter().map(|c| c.n_action_steps).sum::<usize>() >= r.steps);
            assert_eq!(r.chunks[0].skipped_actions, 0);
            assert!(
                r.chunks[1..].iter().all(|c| c.skipped_actions == 2),
                "{:?}",
                r.chunks
            );
            // horizon 8 from index 1 + 2 leaves 5 actions: the 4-step variant fits, none is capped.
            assert!(r
                .chunks
                .iter()
                .all(|c| c.note.as_deref().is_none_or(|n| !n.contains("capped"))));
        }
    }
}

#[test]
fn bench_hvts_pairs_each_hvts_variant_with_its_twin_from_the_config() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    let hvts = r#"scheduler = { kind = "hvts", table = "t.toml", task = "push", n_stages = 2, oracle = { kind = "trajectory" } }"#;
    let variants = |ddim_spacing: &str| {
        format!(
            r#"[[eval.variants]]
label = "ddpm 50"
scheduler = {{ kind = "fixed", n_action_steps = 4, n_denoise_steps = 50 }}

[[eval.variants]]
label = "ddim hvts"
noise = {{ kind = "ddim", num_train_timesteps = 20, timestep_spacing = "trailing" }}
{hvts}

[[eval.variants]]
label = "ddim 25"
noise = {{ kind = "ddim", num_train_timesteps = 20, timestep_spacing = "{ddim_spacing}" }}
scheduler = {{ kind = "fixed", n_action_steps = 4, n_denoise_steps = 25 }}
"#
        )
    };
    let config = |v: &str| {
        let head = &CONFIG[..CONFIG.find("[[eval.variants]]").unwrap()];
        format!("{}{v}", head.replace("WORKERS", ""))
    };
    // The twin candidate differs in timestep spacing: no twin.
    std::fs::write(&file, config(&variants("leading"))).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let e = vadf::bench::hvts::variant_roles(&comp)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("eval.variants") && e.contains("`ddim hvts` (hvts, ddim) has no twin"),
        "{e}"
    );
    // Same noise table: paired; the [noise] defaults inherited by the baseline count too.
    std::fs::write(&file, config(&variants("trailing"))).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let (vs, roles) = vadf::bench::hvts::variant_roles(&comp).unwrap();
    use vadf::bench::hvts::Role;
    assert_eq!(vs.len(), 3);
    assert_eq!(roles, [Role::Baseline, Role::Hvts { twin: 2 }, Role::Twin]);
    // batched episodes do not time one chunk: refused
    let batched =
        config(&variants("trailing")).replace("episodes = 5\n", "episodes = 5\nbatch = 2\n");
    std::fs::write(&file, batched).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let e = vadf::bench::hvts::variant_roles(&comp)
        .unwrap_err()
        .to_string();
    assert!(e.contains("eval.batch") && e.contains("batch = 1"), "{e}");
}

/// `[eval] videos`: the first seeds of every variant filmed as GIFs with one
/// frame per step (and the reset's), linked from report.md; a robot showing
/// no frames is a clear error.
#[test]
fn episode_videos_hold_every_step_and_are_linked_from_the_report() {
    let tmp = tempfile::tempdir().unwrap();
    let (file, ck) = trained(tmp.path());
    let filmed = CONFIG
        .replace("WORKERS", "workers = 2\nvideos = 2")
        .replace("max_steps = 24\n", "max_steps = 24\nobs_image = true\n");
    std::fs::write(&file, &filmed).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let out = tmp.path().join("eval");
    let report =
        vadf::report::evaluate_checkpoints(&comp, std::slice::from_ref(&ck), &out).unwrap();
    assert_eq!(
        report.videos.len(),
        4,
        "2 seeds x 2 variants: {:?}",
        report.videos
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Episode videos"), "{md}");
    for v in &report.videos {
        assert!(md.contains(&format!("]({})", v.path)), "{md}");
        let rec = report.per_checkpoint[0]
            .1
            .iter()
            .find(|r| r.summary.label == v.variant)
            .and_then(|r| r.episodes.iter().find(|e| e.seed == v.seed))
            .unwrap();
        let mut d = gif::DecodeOptions::new()
            .read_info(std::fs::File::open(out.join(&v.path)).unwrap())
            .unwrap();
        let mut frames = 0;
        while d.read_next_frame().unwrap().is_some() {
            frames += 1;
        }
        assert_eq!(frames, rec.steps + 1, "{v:?}");
    }
    assert!(report
        .videos
        .iter()
        .any(|v| v.path == "videos/ddpm-20-seed100001.gif"));

    std::fs::write(&file, CONFIG.replace("WORKERS", "videos = 1")).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let e = vadf::report::evaluate_checkpoints(&comp, std::slice::from_ref(&ck), &out)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no camera frames") && e.contains("obs_image = true"),
        "{e}"
    );
}
