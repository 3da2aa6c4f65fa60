//! `vadf bench aln` end to end on a tiny DP-C and a handful of pick-place
//! demos: both arms, every seed, the same held-out episodes per seed, the
//! report files; and its input errors. Nothing here asserts on time.
#[macro_use]
mod common;

use std::path::Path;

use vadf::bench::aln::{bench_aln, AlnBenchOptions, AlnBenchReport};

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
"#,
    tiny_aln_samplers!(),
);

fn write_config(dir: &Path, text: &str) -> std::path::PathBuf {
    let p = dir.join("bench.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn opts(config: std::path::PathBuf, out: &Path, seeds: usize) -> AlnBenchOptions {
    AlnBenchOptions {
        config,
        seeds,
        steps: None,
        target_loss: None,
        out: out.to_path_buf(),
        threads: Some(1),
        verbose: false,
        allow: Default::default(),
    }
}

#[test]
fn a_tiny_bench_reports_both_arms_and_every_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), TINY);
    let out = tmp.path().join("out");
    let r = bench_aln(&opts(cfg, &out, 2)).unwrap();

    assert_eq!(r.seeds, vec![5, 6], "seeds start at the config's seed");
    assert_eq!(r.steps, 6);
    let names: Vec<&str> = r.arms.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["uniform", "aln"]);
    assert_eq!(r.arms[0].samplers, ("uniform".into(), "uniform".into()));
    assert_eq!(r.arms[1].samplers, ("aln".into(), "aln-reweight".into()));
    for a in &r.arms {
        let seeds: Vec<u64> = a.runs.iter().map(|x| x.seed).collect();
        assert_eq!(seeds, vec![5, 6], "{}", a.name);
        for run in &a.runs {
            let steps: Vec<usize> = run.val_losses.iter().map(|v| v.0).collect();
            assert_eq!(steps, vec![3, 6], "{} seed {}", a.name, run.seed);
            assert!(run.final_val_loss.is_finite() && run.final_val_loss > 0.0);
            assert_eq!(run.final_val_loss, run.val_losses[1].1);
            assert_eq!(run.timed_steps, 6, "the probe sees every training step");
            assert!(run.dir.join("summary.json").is_file());
        }
        assert_eq!(a.final_val.unwrap().n, 2);
    }
    // alternating order: seed 5 uniform then aln, seed 6 aln then uniform
    let order = |arm: usize, i: usize| r.arms[arm].runs[i].order;
    assert_eq!(
        (order(0, 0), order(1, 0), order(1, 1), order(0, 1)),
        (0, 1, 2, 3)
    );

    // a fair comparison: the same held-out episodes for both arms of a seed,
    // and configs that differ only in the sampler tables
    for i in 0..2 {
        let (u, a) = (&r.arms[0].runs[i], &r.arms[1].runs[i]);
        assert_eq!(u.val_episodes, a.val_episodes);
        assert!(!u.val_episodes.is_empty());
        let cfg = |d: &Path| -> toml::Table {
            let text = std::fs::read_to_string(d.join("checkpoints/last/config.toml")).unwrap();
            let mut t: toml::Table = toml::from_str(&text).unwrap();
            let tr = t["train"].as_table_mut().unwrap();
            assert!(tr.remove("timestep_sampler").is_some());
            assert!(tr.remove("episode_sampler").is_some());
            t
        };
        assert_eq!(cfg(&u.dir), cfg(&a.dir));
    }
    // the arms really differ: uniform keeps π uniform, no re-weighting
    for u in &r.arms[0].runs {
        assert!((u.final_sampler_entropy - (20f64).ln()).abs() < 1e-5);
        assert_eq!(u.trajectory_weight_range, None);
    }
    for a in &r.arms[1].runs {
        assert!(a.final_sampler_entropy < (20f64).ln() - 1e-7);
        let (lo, hi) = a.trajectory_weight_range.unwrap();
        assert!(lo < hi, "re-weighting moved the weights: {lo} {hi}");
    }

    // default target: the uniform arm's final mean × 1.1, so uniform reaches it
    // in at least one seed
    let mean_u = r.arms[0].final_val.unwrap().mean;
    assert!((r.target_loss - 1.1 * mean_u).abs() < 1e-12);
    assert!(r.arms[0].reached >= 1);
    for a in &r.arms {
        for run in &a.runs {
            let first = run
                .val_losses
                .iter()
                .find(|v| v.1 <= r.target_loss)
                .map(|v| v.0);
            assert_eq!(run.steps_to_target, first);
        }
    }
    assert_eq!(r.overhead.step_ratio.unwrap().n, 2);
    assert_eq!(r.overhead.sampler_direct.unwrap().n, 2);
    assert_eq!(r.curves.len(), 2);
    assert_eq!(r.curves[1].1.len(), 2);

    // the files
    let back: AlnBenchReport =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(back, r);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| uniform | 5 |") && md.contains("| aln | 6 |"),
        "{md}"
    );
    let svg = std::fs::read_to_string(out.join("val_loss.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("uniform") && svg.contains("aln"));
    let table = r.table();
    assert!(table.contains("uniform+uniform") && table.contains("aln+aln-reweight"));
}

#[test]
fn bad_bench_inputs_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let cfg = write_config(tmp.path(), TINY);
    let e = bench_aln(&opts(cfg.clone(), &out, 0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("--seeds"), "{e}");
    let mut o = opts(cfg, &out, 1);
    o.target_loss = Some(-1.0);
    let e = bench_aln(&o).unwrap_err().to_string();
    assert!(e.contains("--target-loss"), "{e}");

    let no_val = write_config(
        tmp.path(),
        &TINY.replace("val_ratio = 0.25", "val_ratio = 0.0"),
    );
    let e = bench_aln(&opts(no_val, &out, 1)).unwrap_err().to_string();
    assert!(e.contains("val_ratio"), "{e}");

    let start = TINY.find("[train.timestep_sampler]").unwrap();
    let no_aln = write_config(tmp.path(), &TINY[..start]);
    let e = bench_aln(&opts(no_aln, &out, 1)).unwrap_err().to_string();
    assert!(e.contains("train.timestep_sampler"), "{e}");
    assert!(!out.join("report.json").exists(), "nothing ran");
}
