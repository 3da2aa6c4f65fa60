//! The trainer end to end on a tiny MLP denoiser: learning, exact resume,
//! refusal of another model's checkpoint, metrics, ALN wiring.
mod train_support;

use train_support::*;
use vadf_aln::{AlnReweight, AlnReweightParams, UniformEpisodes, UniformTimesteps};
use vadf_runtime::checkpoint::{self, Weights};
use vadf_runtime::trainer::{train, RunSpec, TrainOptions, TrainParts, Trainer};

#[test]
fn resume_continues_exactly_like_the_uninterrupted_run() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let a_dir = tmp.path().join("a");
    let (a, a_parts) = train(aln_parts(32, 1), opts(12), run_spec(&a_dir, None)).unwrap();
    assert_eq!(a.losses.len(), 12);
    let ck6 = a_dir.join("checkpoints/step_00000006");
    assert!(ck6.join("model.safetensors").is_file());
    assert!(a_dir.join("checkpoints/last/ema.safetensors").is_file());

    // a fresh process state: other initial weights, then resume from step 6
    let b_dir = tmp.path().join("b");
    let (b, b_parts) = train(
        aln_parts(32, 2),
        opts(12),
        run_spec(&b_dir, Some(ck6.clone())),
    )
    .unwrap();
    assert_eq!(b.start_step, 6);
    // resuming into the same run directory: the log holds each step once
    let (c, _) = train(
        aln_parts(32, 2),
        opts(12),
        run_spec(&a_dir, Some(ck6.clone())),
    )
    .unwrap();
    assert_eq!(c.losses, a.losses[6..].to_vec());
    let text = std::fs::read_to_string(a_dir.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = text
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(steps, vec![2, 4, 6, 8, 10, 12], "{text}");
    assert_eq!(
        b.losses,
        a.losses[6..].to_vec(),
        "per-step losses after resume"
    );
    assert_eq!(b.trajectory_weights, a.trajectory_weights);
    assert_eq!(
        b.pi_history.last().unwrap().1,
        a.pi_history.last().unwrap().1
    );
    assert_eq!(b.final_val_loss, a.final_val_loss);
    for (name, t) in a_parts.denoiser.var_store().variables() {
        assert!(
            t.equal(&b_parts.denoiser.var_store().variables()[&name]),
            "{name}"
        );
    }
    // the EMA weights of the two final checkpoints agree too
    let mut ea = checkpoint::read_tensors(&a_dir.join("checkpoints/last/ema.safetensors")).unwrap();
    let mut eb = checkpoint::read_tensors(&b_dir.join("checkpoints/last/ema.safetensors")).unwrap();
    ea.sort_by(|x, y| x.0.cmp(&y.0));
    eb.sort_by(|x, y| x.0.cmp(&y.0));
    assert_eq!(ea.len(), 6);
    for ((na, ta), (nb, tb)) in ea.iter().zip(&eb) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "ema {na}");
    }
}

#[test]
fn resume_refuses_a_checkpoint_of_another_model() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let a_dir = tmp.path().join("a");
    train(aln_parts(32, 1), opts(6), run_spec(&a_dir, None)).unwrap();
    let ck = a_dir.join("checkpoints/last");
    let err = Trainer::new(
        aln_parts(24, 1),
        opts(12),
        run_spec(&tmp.path().join("b"), Some(ck.clone())),
    )
    .err()
    .expect("hidden 24 vs 32 must be refused")
    .to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("[24") && err.contains("[32"),
        "{err}"
    );
    // another seed: other split, other normalisers
    let o = TrainOptions {
        seed: 10,
        ..opts(12)
    };
    let err = Trainer::new(
        aln_parts(32, 1),
        o,
        run_spec(&tmp.path().join("c"), Some(ck.clone())),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("resume"), "{err}");
    // the policy loader refuses too
    let mut other = MlpDenoiser::new(dims(), 24, 0);
    let err = checkpoint::load_weights(
        &ck,
        vadf_api::Denoiser::var_store_mut(&mut other),
        Weights::Ema,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("ema.safetensors") && err.contains("l0."),
        "{err}"
    );
}

#[test]
fn training_lowers_the_validation_loss_and_writes_metrics() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let parts = TrainParts {
        denoiser: Box::new(MlpDenoiser::new(dims(), 64, 3)),
        noise: Box::new(ddpm(K)),
        timestep_sampler: Box::new(UniformTimesteps::new(K)),
        episode_sampler: Box::new(UniformEpisodes::default()),
        data: dataset(8, 24, &[]),
        dims: dims(),
        device: tch::Device::Cpu,
    };
    let o = TrainOptions {
        steps: 200,
        batch_size: 32,
        lr: 3e-3,
        warmup_steps: 10,
        val_every: 50,
        checkpoint_every: 0,
        log_every: 25,
        ..opts(0)
    };
    let (s, _) = train(parts, o, run_spec(tmp.path(), None)).unwrap();
    let first = s.val_losses.first().unwrap().1;
    let last = s.final_val_loss.unwrap();
    assert!(last < 0.7 * first, "val loss {first} -> {last}");
    assert!(s.val_losses.len() == 4, "{:?}", s.val_losses);
    assert_eq!(s.trajectory_weights.len(), s.train_episodes.len());
    assert!(!s.loss_per_bucket.is_empty());
    // validation uses fixed noise: the same weights give the same number
    let text = std::fs::read_to_string(tmp.path().join("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 8);
    assert_eq!(lines[0]["step"], 25);
    for key in ["loss", "lr", "sampler_entropy", "step_time_ms"] {
        assert!(lines[0][key].is_number(), "{key}");
    }
    assert!((lines[0]["sampler_entropy"].as_f64().unwrap() - (K as f64).ln()).abs() < 1e-5);
    assert!(lines[1]["val_loss"].is_number() && lines[0]["val_loss"].is_null());
    assert!(tmp.path().join("summary.json").is_file());
    if let Ok(keep) = std::env::var("VADF_KEEP_RUN") {
        for f in std::fs::read_dir(tmp.path()).unwrap() {
            let f = f.unwrap().path();
            if f.is_file() {
                std::fs::copy(&f, std::path::Path::new(&keep).join(f.file_name().unwrap()))
                    .unwrap();
            }
        }
    }
    vadf::report::plots::write_plots(tmp.path(), &s).unwrap();
    for f in [
        "loss.svg",
        "pi_heatmap.svg",
        "loss_per_timestep.svg",
        "trajectory_weights.svg",
    ] {
        let len = std::fs::metadata(tmp.path().join(f)).unwrap().len();
        assert!(len > 1000, "{f}: {len} bytes");
    }
    assert!(tmp.path().join("checkpoints/last/config.toml").is_file());
}

#[test]
fn bad_parts_are_clear_errors() {
    let mut p = aln_parts(16, 0);
    p.timestep_sampler = Box::new(UniformTimesteps::new(50));
    let e = Trainer::new(p, opts(4), RunSpec::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("50 timesteps") && e.contains("20"), "{e}");
    let mut p = aln_parts(16, 0);
    p.data = vadf_api::EpisodeBuffer {
        state_dim: 3,
        action_dim: 2,
        ..dataset(2, 10, &[])
    };
    let e = Trainer::new(p, opts(4), RunSpec::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("dataset") || e.contains("state"), "{e}");
    let e = toml::from_str::<TrainOptions>("steps = 3\nlearning_rate = 1")
        .unwrap_err()
        .to_string();
    assert!(e.contains("learning_rate"), "{e}");
}

#[test]
fn aln_reweight_in_training_raises_the_weights_of_noisy_demos() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let noisy = [1usize, 4];
    let parts = TrainParts {
        denoiser: Box::new(MlpDenoiser::new(dims(), 64, 3)),
        noise: Box::new(ddpm(K)),
        timestep_sampler: Box::new(UniformTimesteps::new(K)),
        episode_sampler: Box::new(AlnReweight::new(AlnReweightParams::default())),
        data: vadf_api::EpisodeBuffer {
            episode_labels: (0..10)
                .map(|e| if noisy.contains(&e) { "noisy" } else { "clean" }.into())
                .collect(),
            ..dataset(10, 24, &noisy)
        },
        dims: dims(),
        device: tch::Device::Cpu,
    };
    let o = TrainOptions {
        steps: 300,
        batch_size: 32,
        lr: 3e-3,
        warmup_steps: 10,
        val_ratio: 0.0,
        val_every: 0,
        log_every: 50,
        ..opts(0)
    };
    let (s, _) = train(parts, o, run_spec(tmp.path(), None)).unwrap();
    let w: Vec<(usize, f32)> = s
        .train_episodes
        .iter()
        .copied()
        .zip(s.trajectory_weights.iter().copied())
        .collect();
    let noisy_min = w
        .iter()
        .filter(|(e, _)| noisy.contains(e))
        .map(|p| p.1)
        .fold(f32::INFINITY, f32::min);
    let clean_max = w
        .iter()
        .filter(|(e, _)| !noisy.contains(e))
        .map(|p| p.1)
        .fold(0.0, f32::max);
    assert!(noisy_min > clean_max, "weights {w:?}");
    // The same, as the bench's table by label reports it.
    let by_label = vadf::bench::aln::labels::compare(&s.weights_by_label());
    assert_eq!(by_label.len(), 1);
    assert_eq!(by_label[0].label, "noisy");
    assert_eq!(by_label[0].episodes, noisy.len());
    // Two noisy episodes leave Welch one degree of freedom: the ratio decides here.
    assert!(by_label[0].ratio > 1.2, "{by_label:?}");
    assert_ne!(
        by_label[0].direction,
        vadf::bench::aln::labels::Direction::Lower
    );
}
