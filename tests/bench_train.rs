//! `vadf bench train`: both sides train the same network from the same
//! weights (their first losses agree), the PyTorch side is skipped with a
//! reason where it has no counterpart, and a bad script is named.
use std::path::PathBuf;

use vadf::bench::train::{bench_train, TorchTrainSide};

const CONFIG: &str = r#"
name = "bench-train"
seed = 1

[policy]
state_dim = 4
action_dim = 2
horizon = 8
n_obs_steps = 2
n_action_steps = 4

[backbone]
kind = "dp-unet"
diffusion_step_embed_dim = 16
down_dims = [16, 32]

[noise]
kind = "ddpm"
num_train_timesteps = 20

[train]
batch_size = 8
lr = 1e-4
warmup_steps = 2
"#;

fn python() -> PathBuf {
    std::env::var_os("VIRTUAL_ENV")
        .map(|v| PathBuf::from(v).join("bin/python3"))
        .unwrap_or_else(|| "python3".into())
}

fn compose(text: &str) -> (tempfile::TempDir, vadf::Composition) {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, text).unwrap();
    let comp = vadf::Composition::load(&file).unwrap();
    (tmp, comp)
}

#[test]
fn both_sides_train_the_same_network_from_the_same_weights() {
    tch::set_num_threads(1);
    let (_tmp, comp) = compose(CONFIG);
    let py = python();
    let side = TorchTrainSide {
        python: &py,
        script: None,
    };
    let b = bench_train(&comp, 2, 0, 2, &side).unwrap();
    assert_eq!(b.ratios.len(), 2);
    assert_eq!((b.batch, b.steps, b.backbone.as_str()), (8, 2, "dp-unet"));
    assert!(b.data.contains("random episodes"), "{}", b.data);
    let (about, torch) = b.torch.as_ref().unwrap();
    assert!(about.contains("PyTorch"), "{about}");
    for t in [&b.rust, torch] {
        assert!(
            t.step_ms > 0.0 && t.samples_per_s > 0.0 && t.rss_mib > 0.0,
            "{t:?}"
        );
        assert!(t.loss_first.is_finite() && t.loss_last.is_finite(), "{t:?}");
    }
    // epsilon prediction from the same initial weights: the same loss level
    let r = b.rust.loss_first / torch.loss_first;
    assert!(
        (0.75..1.33).contains(&r),
        "first losses {} vs {}",
        b.rust.loss_first,
        torch.loss_first
    );
    let table = b.table();
    assert!(
        table.contains("step ms (median)") && table.contains("x\n"),
        "{table}"
    );
}

#[test]
fn the_torch_side_is_skipped_or_named_when_it_cannot_run() {
    tch::set_num_threads(1);
    let py = python();
    let missing = PathBuf::from("/nonexistent/bench_torch_train.py");
    let (_tmp, comp) = compose(CONFIG);
    let side = TorchTrainSide {
        python: &py,
        script: Some(&missing),
    };
    let b = bench_train(&comp, 1, 0, 1, &side).unwrap();
    let why = b.torch.unwrap_err();
    assert!(
        why.contains("/nonexistent/bench_torch_train.py") && why.contains("not found"),
        "{why}"
    );
    let mlp = CONFIG.replace(
        "kind = \"dp-unet\"\ndiffusion_step_embed_dim = 16\ndown_dims = [16, 32]",
        "kind = \"dp-transformer\"\nn_layer = 1\nn_emb = 16\nn_head = 2",
    );
    let (_tmp, comp) = compose(&mlp);
    let side = TorchTrainSide {
        python: &py,
        script: None,
    };
    let b = bench_train(&comp, 1, 0, 1, &side).unwrap();
    let why = b.torch.unwrap_err();
    assert!(
        why.contains("dp-transformer") && why.contains("ConditionalUnet1D"),
        "{why}"
    );
}

/// `vadf bench train --json`: the results as JSON on stdout, nothing else.
#[test]
fn json_prints_the_results_instead_of_the_table() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, CONFIG).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vadf"))
        .args(["bench", "train"])
        .arg(&file)
        .args([
            "--steps",
            "1",
            "--warmup",
            "0",
            "--rounds",
            "1",
            "--torch-script",
            "/nonexistent/x.py",
            "--json",
        ])
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let js: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("stdout is one JSON document");
    assert_eq!(js["backbone"], "dp-unet", "{js}");
    assert_eq!(js["batch"], 8);
    assert!(
        js["torch"]["Err"]
            .as_str()
            .is_some_and(|w| w.contains("not found")),
        "{js}"
    );
}
