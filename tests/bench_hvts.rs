//! `vadf bench hvts` and `--sweep` end to end on a tiny policy: every HVTS
//! variant is judged against its twin with intervals, the sweep runs the
//! paper's grid and K axis against the DDPM-50 twin, and the files are there.
mod train_support;

use vadf::bench::{hvts, sweep};

const CONFIG: &str = r#"
name = "bench-hvts-tiny"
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
max_steps = 16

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
n_stages = 3
ranges = { n_action_steps = [4, 7], n_denoise_steps = [20, 40] }
oracle = { kind = "trajectory" }

[eval]
episodes = 5
workers = 2

[[eval.variants]]
label = "DDPM-50"
noise = { timestep_spacing = "trailing" }
scheduler = { kind = "fixed", n_action_steps = 4, n_denoise_steps = 50 }

[[eval.variants]]
label = "DDPM + HVTS"
noise = { timestep_spacing = "trailing" }

[[eval.variants]]
label = "DDIM-25"
noise = { kind = "ddim", num_train_timesteps = 60, timestep_spacing = "trailing" }
scheduler = { kind = "fixed", n_action_steps = 4, n_denoise_steps = 25 }

[[eval.variants]]
label = "DDIM + HVTS"
noise = { kind = "ddim", num_train_timesteps = 60, timestep_spacing = "trailing" }
scheduler = { table = "schedule-ddim.toml", ranges = { n_denoise_steps = [5, 15] } }

[[eval.variants]]
label = "DDPM-10 (extra)"
noise = { timestep_spacing = "trailing" }
scheduler = { kind = "fixed", n_action_steps = 4, n_denoise_steps = 10 }
"#;

#[test]
fn bench_and_sweep_judge_every_hvts_variant_against_its_twin() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, CONFIG).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let ck = vadf_runtime::train::train(&comp, &tmp.path().join("run"), None)
        .unwrap()
        .last_checkpoint
        .unwrap();
    vadf::cli::hvts::plan_all(&comp, 4, true).unwrap();
    let allow = vadf_runtime::AllowList::none();

    let out = tmp.path().join("bench");
    let b = hvts::bench_hvts(&file, std::slice::from_ref(&ck), 50, &out, &allow).unwrap();
    use hvts::Role::*;
    assert_eq!(
        b.roles,
        [Baseline, Hvts { twin: 0 }, Twin, Hvts { twin: 2 }, Extra]
    );
    assert_eq!(b.verdicts.len(), 2);
    assert_eq!(b.verdicts[1].twin, "DDIM-25");
    let v = &b.verdicts[0];
    assert_eq!((v.twin.as_str(), v.row.episodes), ("DDPM-50", 50));
    assert!(
        v.row.success_ci[0] <= v.row.success.mean && v.row.success.mean <= v.row.success_ci[1],
        "{:?}",
        v.row
    );
    assert!(v.chunk_speedup.is_finite() && v.episode_speedup.is_finite());
    assert_eq!(v.met, v.faster && v.as_successful);
    let md = std::fs::read_to_string(out.join("bench-hvts.md")).unwrap();
    assert!(
        md.contains("vs its twin `DDPM-50`") && md.contains("extra row"),
        "{md}"
    );
    assert!(
        hvts::bench_hvts(&file, std::slice::from_ref(&ck), 49, &out, &allow).is_err(),
        "fewer than 50 episodes"
    );

    let out = tmp.path().join("sweep");
    let s = sweep::bench_sweep(&file, std::slice::from_ref(&ck), 50, &out, &allow).unwrap();
    assert_eq!(
        (
            s.grid.len(),
            s.stages.len(),
            s.ddim.len(),
            s.max_action_steps
        ),
        (9, 4, 3, 7)
    );
    assert!(s.ddim.iter().all(|c| c.verdict.twin == "DDIM-25"));
    assert_eq!(s.grid[8].plan.na, [7, 7], "[12, 16] clamped to the chunk");
    assert_eq!(
        s.stages.iter().map(|c| c.plan.k).collect::<Vec<_>>(),
        [2, 3, 5, 7]
    );
    assert!(s
        .grid
        .iter()
        .chain(&s.stages)
        .all(|c| c.verdict.twin == "DDPM-50"));
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(
        md.contains("## N_a × N_d") && md.contains("## Stages K") && md.contains("## DDIM N_d"),
        "{md}"
    );
    for f in ["sweep.md", "sweep.json", "sweep-heatmap.svg", "config.toml"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    assert!(out.join("tables/ddpm_na4-7_nd10-20_k3.toml").is_file());
}
