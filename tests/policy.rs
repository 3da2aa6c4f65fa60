//! Inference from a trained checkpoint.
mod train_support;

use train_support::*;
use vadf_aln::{UniformEpisodes, UniformTimesteps};
use vadf_api::{rng::seeded, Budget, Observation};
use vadf_runtime::checkpoint::Weights;
use vadf_runtime::policy::{Grouping, Policy};
use vadf_runtime::rollout::ChunkPolicy;
use vadf_runtime::trainer::{train, RunSpec, TrainOptions, TrainParts};

const K: usize = 20;

#[test]
fn policy_from_checkpoint_predicts_the_demonstrated_motion() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(8, 24, &[]);
    let parts = TrainParts {
        denoiser: Box::new(MlpDenoiser::new(dims(), 64, 3)),
        noise: Box::new(ddpm(K)),
        timestep_sampler: Box::new(UniformTimesteps::new(K)),
        episode_sampler: Box::new(UniformEpisodes::default()),
        data: data.clone(),
        dims: dims(),
        device: tch::Device::Cpu,
    };
    let o = TrainOptions {
        steps: 800,
        batch_size: 32,
        lr: 3e-3,
        warmup_steps: 10,
        val_ratio: 0.0,
        val_every: 0,
        log_every: 100,
        seed: 1,
        progress: false,
        ema: vadf_runtime::ema::EmaOptions {
            max_value: 0.99,
            ..Default::default()
        },
        ..Default::default()
    };
    let run = RunSpec {
        run_dir: tmp.path().into(),
        config_toml: String::new(),
        resume: None,
    };
    let (s, _) = train(parts, o, run).unwrap();
    let ck = s.last_checkpoint.unwrap();

    let policy = Policy::from_checkpoint(
        &ck,
        Box::new(MlpDenoiser::new(dims(), 64, 99)),
        Box::new(ddpm(K)),
        Weights::Ema,
        Some(&dims()),
        tch::Device::Cpu,
        0,
    )
    .unwrap();
    let budget = Budget {
        n_action_steps: 4,
        n_denoise_steps: 10,
    };
    // history = steps 4, 5 of episode 2; the expert's actions from step 5 on are the states 6, 7...
    let r = data.episode_range(2);
    let obs = |t: usize| Observation {
        state: data.state_row(r.start + t).to_vec(),
        ..Default::default()
    };
    let hist = [obs(4), obs(5)];
    let a = policy.predict_chunk(&hist, budget, &mut seeded(5)).unwrap();
    assert_eq!(a.actions.len(), 8);
    assert!(a.actions.iter().all(|row| row.len() == 2));
    let b = policy.predict_chunk(&hist, budget, &mut seeded(5)).unwrap();
    assert_eq!(a, b, "same seed, same chunk");
    let mut err = 0.0;
    for i in 0..4 {
        let want = data.action_row(r.start + 5 + i);
        let got = &a.actions[1 + i];
        err += ((got[0] - want[0]).abs() + (got[1] - want[1]).abs()) / 2.0;
    }
    err /= 4.0;
    // actions span about ±3; an untrained model is off by ~3, this one by ~0.3
    assert!(err < 0.8, "mean abs error of the executed actions {err}");

    // ChunkPolicy, as the rollout calls it
    let mut p = policy;
    assert_eq!(p.n_obs_steps(), 2);
    let c = p.predict(&hist, budget).unwrap();
    assert_eq!(c.actions.len(), 8);

    // bad input
    let e = p.predict_chunk(
        &hist,
        Budget {
            n_action_steps: 8,
            n_denoise_steps: 10,
        },
        &mut seeded(0),
    );
    assert!(e
        .unwrap_err()
        .to_string()
        .contains("1 ..= horizon - n_obs_steps + 1 = 7"));
    let bad = [Observation {
        state: vec![0.0; 3],
        ..Default::default()
    }];
    let e = p
        .predict_chunk(&bad, budget, &mut seeded(0))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("state") && e.contains("[2]") && e.contains("[3]"),
        "{e}"
    );
    let nan = [Observation {
        state: vec![f32::NAN, 0.0],
        ..Default::default()
    }];
    assert!(p
        .predict_chunk(&nan, budget, &mut seeded(0))
        .unwrap_err()
        .to_string()
        .contains("NaN"));
    let mut other = dims();
    other.horizon = 16;
    let e = Policy::from_checkpoint(
        &ck,
        Box::new(MlpDenoiser::new(dims(), 64, 99)),
        Box::new(ddpm(K)),
        Weights::Model,
        Some(&other),
        tch::Device::Cpu,
        0,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("horizon: 16") && e.contains("horizon: 8"), "{e}");
}

#[test]
fn train_from_a_config_and_load_the_policy_from_its_checkpoint() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let cfg = r#"
name = "circles"
seed = 3

[policy]
state_dim = 2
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
kind = "test-circles"
episodes = 6
len = 20

[train]
steps = 30
batch_size = 16
lr = 1e-3
warmup_steps = 5
val_ratio = 0.2
val_every = 10
log_every = 10

[train.timestep_sampler]
kind = "aln"
num_train_timesteps = 20
hidden = 16
warmup_steps = 5

[train.episode_sampler]
kind = "aln-reweight"
"#;
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, cfg).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let run = tmp.path().join("run");
    let s = vadf_runtime::train::train(&comp, &run, None).unwrap();
    assert_eq!(s.steps, 30);
    assert_eq!(s.losses.len(), 30);
    assert_eq!(s.trajectory_weights.len(), s.train_episodes.len());
    assert_eq!(s.pi_history.last().unwrap().1.len(), 20);
    let ck = s.last_checkpoint.unwrap();
    // The checkpoint stores the resolved config: the same tables, plus the
    // source file so relative paths keep resolving against its folder.
    let stored: toml::Table =
        toml::from_str(&vadf_runtime::checkpoint::read_config(&ck).unwrap()).unwrap();
    let mut original: toml::Table = toml::from_str(cfg).unwrap();
    original.insert(
        "source_file".into(),
        toml::Value::String(std::path::absolute(&file).unwrap().display().to_string()),
    );
    assert_eq!(stored, original);
    let p = Policy::load(&ck, Weights::Ema, 0, &Default::default()).unwrap();
    let obs = Observation {
        state: vec![1.0, 2.0],
        ..Default::default()
    };
    let c = p
        .predict_chunk(
            &[obs.clone(), obs],
            Budget {
                n_action_steps: 4,
                n_denoise_steps: 5,
            },
            &mut seeded(1),
        )
        .unwrap();
    assert_eq!(c.actions.len(), 8);

    // chunks denoised together are each row's own chunk, whichever grouping
    let rows: Vec<(Vec<Observation>, Budget)> = [(5, 0.5), (3, -1.0), (5, 2.0), (1, 0.0)]
        .into_iter()
        .map(|(n_d, x)| {
            let o = Observation {
                state: vec![x, 1.0 - x],
                ..Default::default()
            };
            let b = Budget {
                n_action_steps: 4,
                n_denoise_steps: n_d,
            };
            (vec![o.clone(), o], b)
        })
        .collect();
    let alone: Vec<_> = rows
        .iter()
        .enumerate()
        .map(|(r, (h, b))| p.predict_chunk(h, *b, &mut seeded(10 + r as u64)).unwrap())
        .collect();
    let histories: Vec<&[Observation]> = rows.iter().map(|(h, _)| h.as_slice()).collect();
    let budgets: Vec<Budget> = rows.iter().map(|(_, b)| *b).collect();
    for grouping in [Grouping::ByDenoiseSteps, Grouping::Longest] {
        let mut rngs: Vec<_> = (0..rows.len()).map(|r| seeded(10 + r as u64)).collect();
        let mut refs: Vec<&mut _> = rngs.iter_mut().collect();
        let together = p
            .predict_chunks(&histories, &budgets, &mut refs, grouping)
            .unwrap();
        for (r, (a, b)) in alone.iter().zip(&together).enumerate() {
            assert_eq!(a.budget, b.budget);
            for (x, y) in a.actions.iter().flatten().zip(b.actions.iter().flatten()) {
                assert!((x - y).abs() < 1e-4, "{grouping:?} row {r}: {x} vs {y}");
            }
        }
    }
    let mut one = [seeded(0)];
    let mut refs: Vec<&mut _> = one.iter_mut().collect();
    let e = p
        .predict_chunks(&histories, &budgets, &mut refs, Grouping::Longest)
        .unwrap_err()
        .to_string();
    assert!(e.contains("one of each per row"), "{e}");

    // a misspelt [train] key names the file and the key
    let bad = cfg.replace("steps = 30", "stepz = 30");
    std::fs::write(&file, bad).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let e = vadf_runtime::train::train(&comp, &run, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("run.toml") && e.contains("stepz"), "{e}");
}
