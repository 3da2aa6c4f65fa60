//! A training run's TensorBoard events, read back by the `tensorboard`
//! package's own `EventAccumulator`: every metrics line's scalars at its
//! step, π(k) as a histogram over the timesteps; a resumed run's file starts
//! with the restart marker that makes TensorBoard drop the later steps.
mod train_support;

use std::path::Path;

const CONFIG: &str = r#"
name = "tensorboard"
seed = 3

[policy]
state_dim = 6
action_dim = 2
horizon = 8
n_obs_steps = 2
n_action_steps = 4

[backbone]
kind = "test-mlp"
hidden = 16

[noise]
kind = "ddpm"
num_train_timesteps = 20

[dataset]
kind = "sim-expert"
task = "push"
episodes = 3

[train]
steps = 4
batch_size = 8
warmup_steps = 1
val_ratio = 0.3
val_every = 2
log_every = 1
checkpoint_every = 2

[train.timestep_sampler]
kind = "aln"
num_train_timesteps = 20
hidden = 8
warmup_steps = 1
"#;

const READER: &str = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
ea = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0, "histograms": 0})
ea.Reload()
print(json.dumps({
    "tags": ea.Tags()["scalars"],
    "loss": [[e.step, e.value] for e in ea.Scalars("train/loss")],
    "val": [[e.step, e.value] for e in ea.Scalars("val/loss")],
    "pi": [[h.step, list(h.histogram_value.bucket)] for h in ea.Histograms("aln/pi")],
}))
"#;

fn read_events(dir: &Path) -> serde_json::Value {
    let python = std::env::var_os("VIRTUAL_ENV")
        .map(|v| Path::new(&v).join("bin/python3"))
        .unwrap_or_else(|| "python3".into());
    let out = std::process::Command::new(python)
        .args(["-c", READER])
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn tensorboard_reads_what_the_trainer_logged() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, CONFIG).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    let run = tmp.path().join("run");
    vadf_runtime::train::train(&comp, &run, None).unwrap();
    let v = read_events(&run);
    let metrics: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let loss = v["loss"].as_array().unwrap();
    assert_eq!(
        loss.len(),
        metrics.len(),
        "one scalar per metrics line: {v}"
    );
    for (e, m) in loss.iter().zip(&metrics) {
        assert_eq!(e[0], m["step"]);
        let (a, b) = (e[1].as_f64().unwrap(), m["loss"].as_f64().unwrap());
        assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "{a} vs {b}");
    }
    assert!(!v["val"].as_array().unwrap().is_empty(), "{v}");
    for tag in ["train/lr", "train/step_time_ms", "aln/pi_entropy"] {
        assert!(
            v["tags"].as_array().unwrap().iter().any(|t| t == tag),
            "{tag}: {v}"
        );
    }
    let pi = v["pi"].as_array().unwrap();
    let last = pi.last().unwrap()[1].as_array().unwrap();
    assert_eq!(last.len(), 20, "one bucket per timestep");
    let total: f64 = last.iter().map(|x| x.as_f64().unwrap()).sum();
    assert!((total - 1.0).abs() < 1e-5, "π sums to {total}");

    // resumed from step 2: the new file's restart marker drops steps 3 and 4 of the first
    let ck = run.join("checkpoints");
    let step2 = std::fs::read_dir(&ck)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("step_")
        });
    if let Some(step2) = step2 {
        vadf_runtime::train::train(&comp, &run, Some(step2)).unwrap();
        let v = read_events(&run);
        let steps: Vec<i64> = v["loss"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e[0].as_i64().unwrap())
            .collect();
        assert_eq!(steps, [1, 2, 3, 4], "each step once after the restart");
    } else {
        panic!("no step_ checkpoint in {}", ck.display());
    }
}
