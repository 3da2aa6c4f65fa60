//! `vadf bench aln` end to end on a tiny DP-C, a handful of pick-place demos
//! and two-episode evaluations: the λ sweep, every arm × seed, a success
//! entry per checkpoint and schedule, fair pairs (same held-out episodes,
//! configs that differ only in the samplers), the report files; and its
//! input errors. Nothing here asserts on time or on which arm wins.
#[macro_use]
mod common;

use std::path::Path;

use vadf::bench::aln::{bench_aln, AlnBenchOptions, AlnBenchReport, BenchPlan};

const TINY: &str = concat!(
    r#"
name = "bench-aln-tiny"
seed = 5
device = "cpu"
"#,
    tiny_dpc_tables!(),
    r#"
[train]
steps = 6
batch_size = 8
lr = 1e-3
warmup_steps = 2
val_ratio = 0.25
val_every = 3
val_max_windows = 16
log_every = 3

[robot]
kind = "sim"
task = "pick-place"
max_steps = 16

[scheduler]
kind = "fixed"
n_action_steps = 8
n_denoise_steps = 2

[eval]
episodes = 2
first_seed = 100000

[[eval.variants]]
label = "DDPM-2"
noise = { timestep_spacing = "trailing" }

[[eval.variants]]
label = "DDIM-2"
noise = { kind = "ddim", timestep_spacing = "trailing" }
"#,
    tiny_aln_samplers!(),
);

fn write_config(dir: &Path, text: &str) -> std::path::PathBuf {
    let p = dir.join("bench.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn plan() -> BenchPlan {
    BenchPlan {
        arms: ["uniform", "aln-mean", "aln-best", "kim+rw"]
            .map(String::from)
            .to_vec(),
        seeds: 2,
        steps: None,
        eval_every: 3,
        episodes: None,
        target_success: 0.5,
        lambdas: vec![1.0, 10.0],
        sweep_seed: 100,
    }
}

fn opts(config: std::path::PathBuf, out: &Path, plan: BenchPlan) -> AlnBenchOptions {
    AlnBenchOptions {
        config,
        plan,
        out: out.to_path_buf(),
        threads: Some(1),
        verbose: false,
        allow: Default::default(),
    }
}

#[test]
fn a_tiny_bench_evaluates_every_arm_seed_and_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let r = bench_aln(&opts(write_config(tmp.path(), TINY), &out, plan())).unwrap();

    assert_eq!(r.seeds, vec![5, 6], "seeds start at the config's seed");
    assert_eq!(r.schedules, ["DDPM-2", "DDIM-2"]);
    assert_eq!(r.episodes, (2, 100_000));
    let sweep = r.sweep.as_ref().unwrap();
    assert_eq!(sweep.seed, 100);
    assert_eq!(sweep.points.len(), 2);
    let best = sweep.best.unwrap();
    let names: Vec<&str> = r.arms.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["uniform", "aln-mean", "aln-best", "kim+rw"]);
    assert_eq!(r.arms[3].samplers, ("kim".into(), "aln-reweight".into()));
    // aln-best reuses aln-mean's runs exactly when the sweep picked λ = 10
    assert_eq!(r.arms[2].same_as.is_some(), best == 10.0);
    for a in &r.arms {
        let seeds: Vec<u64> = a.runs.iter().map(|x| x.seed).collect();
        assert_eq!(seeds, vec![5, 6], "{}", a.name);
        for run in &a.runs {
            let got: Vec<(usize, &str, usize)> = run
                .success
                .iter()
                .map(|s| (s.step, s.schedule.as_str(), s.episodes))
                .collect();
            assert_eq!(
                got,
                [
                    (3, "DDPM-2", 2),
                    (3, "DDIM-2", 2),
                    (6, "DDPM-2", 2),
                    (6, "DDIM-2", 2)
                ],
                "{} seed {}",
                a.name,
                run.seed
            );
            assert_eq!(run.timed_steps, 6, "the probe sees every training step");
            assert!(run.final_val_loss.is_finite());
            assert!(run.dir.join("pi_heatmap.svg").is_file());
        }
        assert_eq!(a.schedules.len(), 2);
        assert_eq!(a.schedules[0].curve.len(), 2);
        assert_eq!(a.schedules[0].vs_uniform.is_none(), a.name == "uniform");
        assert_eq!(a.overhead.is_none(), a.name == "uniform");
    }
    // fair pairs: the same held-out episodes, configs that differ only in the samplers
    for i in 0..2 {
        let (u, k) = (&r.arms[0].runs[i], &r.arms[3].runs[i]);
        assert_eq!(u.val_episodes, k.val_episodes);
        let cfg = |d: &Path| -> toml::Table {
            let text = std::fs::read_to_string(d.join("checkpoints/last/config.toml")).unwrap();
            let mut t: toml::Table = toml::from_str(&text).unwrap();
            let tr = t["train"].as_table_mut().unwrap();
            assert!(tr.remove("timestep_sampler").is_some());
            assert!(tr.remove("episode_sampler").is_some());
            t
        };
        assert_eq!(cfg(&u.dir), cfg(&k.dir));
        assert!(u.dir.join("checkpoints/step_00000003").is_dir());
    }
    // 16 control steps cannot finish a pick-place: the report says the verdicts compare nothing
    assert!(
        r.notes().contains("every success rate is 0 %"),
        "{}",
        r.notes()
    );
    // the files
    let back: AlnBenchReport =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(back, r);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| kim+rw | kim+aln-reweight |"), "{md}");
    assert!(md.contains("runs/aln-mean/seed-5/pi_heatmap.svg"), "{md}");
    let svg = std::fs::read_to_string(out.join("curves.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("DDIM-2") && svg.contains("kim+rw"));
}

#[test]
fn bad_bench_inputs_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let cfg = write_config(tmp.path(), TINY);
    let err = |p: BenchPlan, cfg: &Path| {
        bench_aln(&opts(cfg.to_path_buf(), &out, p))
            .unwrap_err()
            .to_string()
    };
    let mut p = plan();
    p.arms.push("fancy".into());
    let e = err(p, &cfg);
    assert!(e.contains("unknown arm `fancy`"), "{e}");
    let mut p = plan();
    p.arms.remove(0);
    assert!(err(p, &cfg).contains("include it"));
    let mut p = plan();
    p.seeds = 0;
    assert!(err(p, &cfg).contains("--seeds"));

    let start = TINY.find("[robot]").unwrap();
    let end = TINY.find("[train.timestep_sampler]").unwrap();
    let no_robot = write_config(tmp.path(), &format!("{}{}", &TINY[..start], &TINY[end..]));
    let e = err(plan(), &no_robot);
    assert!(e.contains("robot"), "{e}");
    let no_val = write_config(
        tmp.path(),
        &TINY.replace("val_ratio = 0.25", "val_ratio = 0.0"),
    );
    assert!(err(plan(), &no_val).contains("val_ratio"));
    let bad_aln = write_config(tmp.path(), &TINY.replace("hidden = 16", "hidden = 0"));
    let e = err(plan(), &bad_aln);
    assert!(e.contains("arm `aln-mean`") && e.contains("hidden"), "{e}");
    assert!(!out.join("report.json").exists(), "nothing ran");
}
