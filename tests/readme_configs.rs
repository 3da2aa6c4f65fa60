//! Every ```toml block of every README is a config users copy: each must
//! parse and, merged over a small base config (the block's keys win, nested
//! tables merge, a different `kind` replaces the table), pass `vadf validate`
//! with the built-in plugins. A snippet in an old schema (`[policy.denoiser]`)
//! fails here.
use std::path::{Path, PathBuf};

use vadf::Composition;
use vadf_runtime::eval::inherit;

/// What the fragments are merged over: the demo's shapes, DDPM, an HVTS scheduler
/// with a trajectory oracle (so `[scheduler.oracle]` fragments have a home).
const BASE: &str = r#"
name = "readme"
[policy]
state_dim = 8
action_dim = 3
horizon = 16
n_obs_steps = 2
n_action_steps = 8
[noise]
kind = "ddpm"
[scheduler]
kind = "hvts"
table = "schedule.toml"
task = "the task"
n_stages = 5
[scheduler.oracle]
kind = "trajectory"
"#;

fn readmes(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let p = entry.path();
        let name = entry.file_name().to_string_lossy().to_string();
        if p.is_dir() {
            if !name.starts_with('.') && name != "target" && name != "runs" {
                readmes(&p, out);
            }
        } else if name == "README.md" {
            out.push(p);
        }
    }
}

/// The ```toml blocks of a Markdown file with their first line number.
fn toml_blocks(text: &str) -> Vec<(usize, String)> {
    let mut blocks = Vec::new();
    let mut current: Option<(usize, String)> = None;
    for (i, line) in text.lines().enumerate() {
        let fence = line.trim_start();
        match &mut current {
            None if fence.starts_with("```toml") => current = Some((i + 2, String::new())),
            Some(_) if fence.starts_with("```") => blocks.extend(current.take()),
            Some((_, body)) => {
                body.push_str(line);
                body.push('\n');
            }
            None => {}
        }
    }
    blocks
}

/// A Cargo manifest snippet (a plugin crate's `[dev-dependencies]`...), not a config.
fn is_cargo_manifest(t: &toml::Table) -> bool {
    [
        "package",
        "dependencies",
        "dev-dependencies",
        "features",
        "workspace",
    ]
    .iter()
    .any(|k| t.contains_key(*k))
}

/// Plugins linked only with a cargo feature this test binary may lack.
fn is_feature_gated(readme: &Path) -> bool {
    readme.starts_with("vlm-providers/qwen-local") && !cfg!(feature = "qwen-local")
}

/// Validates `config` written into a scratch folder. The files a snippet
/// names (`path = "models/eps_net.pt"`) are the reader's own: each one
/// validation reports missing is created empty there and validation runs
/// again, so every other check still applies.
fn validate_in_scratch(config: &toml::Table) -> Result<(), String> {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("readme.toml");
    let text = toml::to_string(config).unwrap();
    for _ in 0..8 {
        let result = Composition::from_str(&file, &text)
            .map_err(vadf_api::VadfError::from)
            .and_then(|c| c.validate().map_err(Into::into));
        let Err(e) = result else { return Ok(()) };
        let msg = vadf::error_chain(&e);
        match missing_file(&msg, dir.path()) {
            Some(p) => {
                std::fs::create_dir_all(p.parent().unwrap()).unwrap();
                std::fs::write(&p, b"").unwrap();
            }
            None => return Err(msg),
        }
    }
    Err("more than 8 missing files".into())
}

/// The file inside `dir` that `msg` says does not exist.
fn missing_file(msg: &str, dir: &Path) -> Option<PathBuf> {
    let end = msg.find(" does not exist")?;
    let start = msg[..end].rfind(dir.to_str()?)?;
    let p = PathBuf::from(&msg[start..end]);
    (!p.exists()).then_some(p)
}

#[test]
fn every_toml_block_in_every_readme_is_a_valid_config() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    readmes(root, &mut files);
    files.sort();
    let base: toml::Table = toml::from_str(BASE).unwrap();
    let (mut checked, mut failures) = (0, Vec::new());
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        let rel = file.strip_prefix(root).unwrap();
        for (line, block) in toml_blocks(&text) {
            let at = format!("{}:{line}", rel.display());
            let fragment: toml::Table = match toml::from_str(&block) {
                Ok(t) => t,
                Err(e) => {
                    failures.push(format!("{at}: not TOML: {e}"));
                    continue;
                }
            };
            // `[plugins] load` names a library on the reader's machine;
            // tests/dynamic_plugin.rs loads real ones through such configs.
            if is_cargo_manifest(&fragment)
                || is_feature_gated(rel)
                || fragment.contains_key("plugins")
            {
                continue;
            }
            if let Err(e) = validate_in_scratch(&inherit(&base, &fragment)) {
                failures.push(format!("{at}: {e}"));
            }
            checked += 1;
        }
    }
    assert!(
        checked >= 15,
        "only {checked} toml blocks found under {}",
        root.display()
    );
    assert!(
        failures.is_empty(),
        "README config blocks that do not validate:\n{}",
        failures.join("\n")
    );
}

#[test]
fn an_old_schema_snippet_is_refused() {
    let base: toml::Table = toml::from_str(BASE).unwrap();
    let old: toml::Table = toml::from_str("[policy.denoiser]\nkind = \"dp-unet\"\n").unwrap();
    let merged = toml::to_string(&inherit(&base, &old)).unwrap();
    assert!(Composition::from_str(Path::new("old.toml"), &merged).is_err());
}

#[test]
fn blocks_are_found_with_their_line() {
    let md = "text\n```toml\na = 1\n```\n\n```toml\nb = 2\n```\n";
    assert_eq!(
        toml_blocks(md),
        vec![(3, "a = 1\n".to_string()), (7, "b = 2\n".to_string())]
    );
}
