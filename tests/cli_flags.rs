//! The command line's common flags: `--set KEY=VALUE` (typed by the
//! config's schema, errors naming the key, stored in the run's resolved
//! config), `-v` / `-q` (the log level) and `vadf eval --json`.
use std::process::Command;

const CONFIG: &str = r#"
name = "set"
seed = 1

[policy]
state_dim = 6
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

[dataset]
kind = "sim-expert"
task = "push"
episodes = 2

[train]
steps = 50
batch_size = 8
warmup_steps = 1
val_ratio = 0.0
log_every = 1
"#;

fn vadf(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .args(args)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[test]
fn overrides_are_checked_by_the_schema_and_stored_with_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    std::fs::write(&file, CONFIG).unwrap();
    let f = file.to_str().unwrap();
    // a wrong type and an unknown key name their paths
    let (ok, text) = vadf(&["validate", f, "--set", "train.batch_size=many"]);
    assert!(!ok && text.contains("batch_size"), "{text}");
    let (ok, text) = vadf(&["validate", f, "--set", "train.batch_sise=8"]);
    assert!(!ok && text.contains("batch_sise"), "{text}");
    let (ok, text) = vadf(&["validate", f, "--set", "train.steps"]);
    assert!(!ok && text.contains("expected KEY=VALUE"), "{text}");
    // a run with two overrides: 2 steps instead of 50, and the stored config says so
    let run = tmp.path().join("run");
    let (ok, text) = vadf(&[
        "train",
        f,
        "--run-dir",
        run.to_str().unwrap(),
        "--set",
        "train.steps=2",
        "--set",
        "backbone.down_dims=[8, 16]",
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("trained 2 steps"), "{text}");
    let stored: toml::Table =
        toml::from_str(&std::fs::read_to_string(run.join("checkpoints/last/config.toml")).unwrap())
            .unwrap();
    assert_eq!(stored["train"]["steps"].as_integer(), Some(2));
    let dims = stored["backbone"]["down_dims"].as_array().unwrap();
    assert_eq!(
        dims.iter()
            .map(|d| d.as_integer().unwrap())
            .collect::<Vec<_>>(),
        [8, 16]
    );
}

/// `-v` / `-q` set the log level of stderr (`VADF_LOG` unset): HVTS's note
/// that it capped the default N_a range is an info line.
#[test]
fn verbosity_flags_set_the_log_level() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    let hvts = "[scheduler]\nkind = \"hvts\"\ntable = \"t.toml\"\ntask = \"push\"\nn_stages = 2\noracle = { kind = \"trajectory\" }\n";
    std::fs::write(&file, format!("{CONFIG}{hvts}")).unwrap();
    let f = file.to_str().unwrap();
    let run = |flags: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_vadf"))
            .args(flags)
            .args(["validate", f])
            .env_remove("VADF_LOG")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    assert!(!run(&[]).contains("INFO"));
    assert!(run(&["-v"]).contains("capped at"));
    assert!(run(&["-q"]).is_empty());
    let (ok, text) = vadf(&["-q", "-v", "validate", f]);
    assert!(!ok && text.contains("cannot be used with"), "{text}");
}

#[test]
fn eval_json_prints_the_rows_it_wrote() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("run.toml");
    let config = format!(
        "{CONFIG}\n[robot]\nkind = \"sim\"\ntask = \"push\"\nmax_steps = 12\n\n[scheduler]\nkind = \"fixed\"\nn_action_steps = 4\nn_denoise_steps = 3\n\n[eval]\nepisodes = 2\nworkers = 1\n"
    );
    std::fs::write(&file, config).unwrap();
    let f = file.to_str().unwrap();
    let run = tmp.path().join("run");
    let (ok, text) = vadf(&[
        "train",
        f,
        "--run-dir",
        run.to_str().unwrap(),
        "--set",
        "train.steps=2",
    ]);
    assert!(ok, "{text}");
    let ckpt = run.join("checkpoints").join("last");
    let out = tmp.path().join("eval");
    let o = Command::new(env!("CARGO_BIN_EXE_vadf"))
        .args([
            "eval",
            f,
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--json",
            "-q",
        ])
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // stdout is one JSON document: the rows report.json holds, and where the report is
    let printed: serde_json::Value = serde_json::from_str(&stdout).expect("stdout is JSON");
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(printed["rows"], written["rows"]);
    assert_eq!(printed["rows"].as_array().map(|r| r.len()), Some(1));
    assert!(printed["report"].as_str().unwrap().ends_with("report.md"));
}
