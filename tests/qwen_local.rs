//! `vadf` built with the `qwen-local` feature: the plugin is listed, and
//! `vadf hvts plan` runs end to end on a tiny random Qwen2-VL (written by
//! `tools/make_tiny_qwen2vl.py`) through examples/configs/hvts-qwen-local.toml.
//! The model's replies are noise, so the oracle repairs them or falls back to
//! its heuristics, and the log says which; the table it writes is a valid one.
//!
//! Run by `scripts/qwen-engine.sh` (the patched mistral.rs, transformers).
#![cfg(feature = "qwen-local")]

mod common;

use std::process::Command;

fn vadf() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vadf"))
}

#[test]
fn plugins_lists_qwen_local() {
    let out = vadf().arg("plugins").output().unwrap();
    assert!(out.status.success());
    let table = String::from_utf8_lossy(&out.stdout);
    let row = table
        .lines()
        .find(|l| l.split_whitespace().nth(1) == Some("qwen-local"))
        .unwrap_or_else(|| panic!("no qwen-local row:\n{table}"));
    assert!(row.starts_with("vlm ") && row.contains("built-in"), "{row}");
}

#[test]
fn hvts_plan_runs_on_the_tiny_model_and_says_what_it_repaired() {
    let work = tempfile::tempdir().unwrap();
    let model = work.path().join("tiny-qwen2vl");
    let python = std::env::var("VADF_PYTHON").unwrap_or_else(|_| "python3".into());
    let made = Command::new(&python)
        .arg(common::root().join("tools/make_tiny_qwen2vl.py"))
        .arg(&model)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    // The example config as committed, pointed at this model.
    let example =
        std::fs::read_to_string(common::root().join("examples/configs/hvts-qwen-local.toml"))
            .unwrap();
    let line = "model_dir = \"../../runs/tiny-qwen2vl\"";
    assert!(example.contains(line), "the example's model_dir line moved");
    // Shorter replies than the example's 96 tokens keep the unoptimised
    // test build quick; the path is the same.
    let limit = "max_tokens = 96";
    assert!(
        example.contains(limit),
        "the example's max_tokens line moved"
    );
    let config = work.path().join("hvts-qwen-local.toml");
    std::fs::write(
        &config,
        example
            .replace(line, &format!("model_dir = \"{}\"", model.display()))
            .replace(limit, "max_tokens = 32"),
    )
    .unwrap();

    let out = vadf()
        .args(["hvts", "plan"])
        .arg(&config)
        .args(["--demos", "2", "--force"])
        .env("VADF_LOG", "vadf=info")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "vadf hvts plan failed:\n{log}");
    // The requests went through the engine ...
    assert!(log.contains("qwen-local: qwen2_vl loaded on cpu"), "{log}");
    assert!(
        log.contains("prompt +") && log.contains("generated tokens"),
        "{log}"
    );
    // ... and the nonsense was repaired or replaced, and said so.
    assert!(
        log.contains("repaired VLM reply")
            || log.contains("using the heuristic fallback")
            || log.contains("used the heuristic"),
        "{log}"
    );
    // The table it wrote shows as a schedule of the config's stages.
    let table = work.path().join("schedule-qwen-local.toml");
    assert!(table.is_file(), "no table written:\n{log}");
    let shown = vadf().args(["hvts", "show"]).arg(&table).output().unwrap();
    assert!(
        shown.status.success(),
        "{}",
        String::from_utf8_lossy(&shown.stderr)
    );
    let text = std::fs::read_to_string(&table).unwrap();
    let stages = text.lines().filter(|l| l.trim() == "[[stages]]").count();
    assert_eq!(stages, 5, "{text}");
}
