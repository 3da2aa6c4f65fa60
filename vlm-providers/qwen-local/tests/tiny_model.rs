//! The real path on tiny randomly initialised Qwen2-VLs written by
//! `tools/make_tiny_qwen2vl.py` (transformers): load through `qwen-local`,
//! send images and a prompt, get text back; greedy decoding of three images
//! gives the tokens transformers gives on the same model and prompt. The
//! replies' content is noise; tokens, images and the shared engine are checked.
//!
//! Needs the `engine` feature (built with the patched mistral.rs) and Python
//! with transformers and pillow (scripts/requirements-qwen.txt); all of it is
//! what `scripts/qwen-engine.sh` sets up and runs.
#![cfg(feature = "engine")]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};

use common::ctx;
use vadf_api::{ContentPart, Decoding, Registry, RgbFrame, Vlm, VlmRequest};

fn python() -> String {
    std::env::var("VADF_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn tool(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tools")
        .join(name)
}

/// The fixture of `arch` and `seed` (weights drawn with `init_std`, else
/// transformers' init), written once per target dir and version of the
/// script (its folder name carries a hash of the script, so a changed
/// script is not served a stale model), whole or not at all.
fn fixture_with(arch: &str, seed: u64, init_std: Option<f64>) -> PathBuf {
    static WRITING: Mutex<()> = Mutex::new(());
    let _one_at_a_time = WRITING.lock().unwrap_or_else(|e| e.into_inner());
    let script = tool("make_tiny_qwen2vl.py");
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    std::hash::Hash::hash(&std::fs::read(&script).unwrap(), &mut hasher);
    let version = std::hash::Hasher::finish(&hasher);
    let mut args = vec![
        "--arch".to_string(),
        arch.into(),
        "--seed".into(),
        seed.to_string(),
    ];
    let mut name = format!("tiny-{arch}-seed{seed}");
    if let Some(std) = init_std {
        name.push_str(&format!("-std{std}"));
        args.extend(["--init-std".into(), std.to_string()]);
    }
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let dir = tmp.join(format!("{name}-{version:016x}"));
    if !dir.is_dir() {
        let partial = tmp.join(format!("{name}-{version:016x}.partial"));
        let _ = std::fs::remove_dir_all(&partial);
        let out = Command::new(python())
            .arg(&script)
            .arg(&partial)
            .args(&args)
            .output()
            .unwrap_or_else(|e| panic!("cannot run {}: {e}", python()));
        assert!(
            out.status.success(),
            "make_tiny_qwen2vl.py failed (needs transformers: pip install -r scripts/requirements-qwen.txt):\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::rename(&partial, &dir).unwrap();
    }
    dir
}

/// The fixture most tests use.
fn fixture() -> PathBuf {
    fixture_with("qwen2_vl", 0, None)
}

fn table(extra: &str) -> toml::Table {
    toml::from_str(&format!(
        "kind = \"qwen-local\"\nmodel_dir = \"{}\"\ndevice = \"cpu\"\n{extra}",
        fixture().display()
    ))
    .unwrap()
}

fn gradient(w: u32, h: u32, seed: u8) -> RgbFrame {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&[
                (x as u8).wrapping_mul(3).wrapping_add(seed),
                (y as u8).wrapping_mul(5),
                seed,
            ]);
        }
    }
    RgbFrame {
        width: w,
        height: h,
        data,
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

#[test]
fn tiny_qwen2vl_answers_two_images_and_a_prompt() {
    let reg = Registry::with_builtins().unwrap();
    assert!(
        reg.names(vadf_api::PluginKind::Vlm).contains(&"qwen-local"),
        "qwen-local is registered"
    );
    let t = table("");
    reg.validate(
        &ctx(&reg, Path::new("test.toml")),
        vadf_api::PluginKind::Vlm,
        &t,
    )
    .unwrap();
    let vlm = reg
        .build_vlm(&ctx(&reg, Path::new("test.toml")), &t)
        .unwrap();
    let name = fixture()
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    assert!(name.starts_with("tiny-qwen2_vl-seed0-"), "{name}");
    assert_eq!(vlm.describe(), format!("qwen-local/{name}"));

    let request = VlmRequest {
        system: Some("You are a robot task planner.".into()),
        parts: vec![
            ContentPart::Image(gradient(320, 240, 0)),
            ContentPart::Image(gradient(96, 128, 90)),
            ContentPart::Text("Which stage is the robot in? Answer in JSON.".into()),
        ],
        decoding: Decoding {
            max_tokens: 24,
            ..Decoding::default()
        },
    };
    let reply = rt().block_on(vlm.chat(&request)).unwrap();
    let usage = reply.usage.expect("the engine reports usage");
    // Two 448x448 images are 2 x (448/14)^2 / 2^2 = 2 x 256 image tokens,
    // plus the chat template and the text.
    assert!(
        usage.prompt_tokens > 512 && usage.prompt_tokens < 700,
        "prompt tokens {}",
        usage.prompt_tokens
    );
    assert!(
        usage.completion_tokens >= 1 && usage.completion_tokens <= 24,
        "generated {} tokens (limit 24)",
        usage.completion_tokens
    );
    // Noise, but something came back unless the model stopped at once.
    assert!(
        !reply.text.is_empty() || usage.completion_tokens <= 1,
        "{reply:?}"
    );

    // Text only, on the same model, from inside a multi-thread runtime.
    let text_only = VlmRequest {
        system: None,
        parts: vec![ContentPart::Text("List the stages.".into())],
        decoding: Decoding {
            max_tokens: 8,
            temperature: 0.0,
            ..Decoding::default()
        },
    };
    let mt = tokio::runtime::Runtime::new().unwrap();
    let r2 = mt.block_on(vlm.chat(&text_only)).unwrap();
    let u2 = r2.usage.unwrap();
    assert!(
        u2.prompt_tokens < 100,
        "no image tokens: {}",
        u2.prompt_tokens
    );
    assert!(u2.completion_tokens <= 8);
    // Greedy decoding is reproducible.
    let r3 = mt.block_on(vlm.chat(&text_only)).unwrap();
    assert_eq!(r2.text, r3.text);
}

#[test]
fn one_engine_per_model_and_options() {
    let reg = Registry::with_builtins().unwrap();
    let params = |extra: &str| {
        vadf_qwen_local::check(&ctx(&reg, Path::new("test.toml")), &table(extra)).unwrap()
    };
    let (p1, d1) = params("");
    let a = vadf_qwen_local::QwenLocalVlm::load(p1, d1).unwrap();
    // Other image options and max_images share the engine ...
    let (p2, d2) =
        params("max_images = 2\nimage = { size = 224, min_pixels = 3136, max_pixels = 1003520 }");
    let b = vadf_qwen_local::QwenLocalVlm::load(p2, d2).unwrap();
    assert!(Arc::ptr_eq(a.engine(), b.engine()));
    assert_eq!(a.engine().device(), "cpu");
    assert_eq!(a.engine().arch(), vadf_qwen_local::Arch::Qwen2Vl);
    // ... another dtype is another engine.
    let (p3, d3) = params("dtype = \"f32\"");
    let c = vadf_qwen_local::QwenLocalVlm::load(p3, d3).unwrap();
    assert!(!Arc::ptr_eq(a.engine(), c.engine()));
    let r = rt()
        .block_on(c.chat(&VlmRequest {
            system: None,
            parts: vec![
                ContentPart::Image(gradient(64, 64, 7)),
                ContentPart::Text("stage?".into()),
            ],
            decoding: Decoding {
                max_tokens: 4,
                ..Decoding::default()
            },
        }))
        .unwrap();
    assert!(r.usage.unwrap().prompt_tokens > 256);
}

#[test]
fn bad_weights_fail_with_the_loader_message_not_a_panic() {
    // A copy of the fixture whose weights are truncated.
    let src = fixture();
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("tiny-qwen2vl-truncated");
    std::fs::create_dir_all(&dir).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
    }
    let w = dir.join("model.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let reg = Registry::with_builtins().unwrap();
    let t: toml::Table = toml::from_str(&format!(
        "kind = \"qwen-local\"\nmodel_dir = \"{}\"\ndevice = \"cpu\"",
        dir.display()
    ))
    .unwrap();
    let e = reg
        .build_vlm(&ctx(&reg, Path::new("test.toml")), &t)
        .err()
        .expect("truncated weights fail")
        .to_string();
    assert!(
        e.contains("loading") && e.contains("tiny-qwen2vl-truncated"),
        "{e}"
    );
}

/// What `tools/qwen2vl_reference.py` prints.
#[derive(serde::Deserialize, Debug)]
struct Reference {
    prompt_tokens: u64,
    completion_ids: Vec<u32>,
    text: String,
    min_logit_gap: f64,
}

#[test]
fn greedy_decoding_of_three_images_matches_transformers() {
    // Three images, then 16 decode steps whose M-RoPE positions follow
    // them. Against the crates.io mistral.rs 0.8.1 every decode step failed
    // (mistral.rs#1786), decoded positions were one too far and the third
    // image took the second's embeddings (patches/mistralrs-core-0.8.1.patch).
    // Weights of std 0.5 (not transformers' 0.02, under which attention is
    // nearly uniform, blind to positions and images) make each of those
    // change the tokens; this seed does not stop early and has no near-ties.
    matches_transformers(&fixture_with("qwen2_vl", 1, Some(0.5)), "qwen2_vl");
}

#[test]
fn greedy_decoding_of_three_images_matches_transformers_qwen2_5_vl() {
    // The same for Qwen2.5-VL (the patch fixes both): its vision tower
    // attends within windows in one block and over the image in the other.
    matches_transformers(&fixture_with("qwen2_5_vl", 1, Some(0.5)), "qwen2_5_vl");
}

/// Greedy decoding of three images and a prompt through `qwen-local` (f32)
/// gives transformers' text and token counts on the model in `dir`.
fn matches_transformers(dir: &Path, arch: &str) {
    let work = tempfile::tempdir().unwrap();
    let frames = [
        gradient(448, 448, 0),
        gradient(448, 448, 90),
        gradient(448, 448, 180),
    ];
    let system = "You are a robot task planner.";
    let text = "Which stage is the robot in? Answer in JSON.";
    let placeholder = vadf_qwen_local::prompt::IMAGE_PLACEHOLDER;
    let mut reference = Command::new(python());
    reference
        .arg(tool("qwen2vl_reference.py"))
        .arg(dir)
        .args(["--system", system, "--max-new-tokens", "16"])
        .arg("--user")
        .arg(format!("{}{text}", placeholder.repeat(frames.len())));
    // The images as qwen-local sends them (fitted and padded to 448x448).
    for (i, f) in frames.iter().enumerate() {
        let img = vadf_vlm_common::preprocess::preprocess(f, &Default::default()).unwrap();
        let path = work.path().join(format!("image{i}.png"));
        img.save(&path).unwrap();
        reference.arg("--image").arg(path);
    }
    let out = reference.output().unwrap();
    assert!(
        out.status.success(),
        "qwen2vl_reference.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want: Reference = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    assert_eq!(
        want.completion_ids.len(),
        16,
        "the reference stopped early: {want:?}"
    );
    // Two engines' float rounding (~1e-6) must not decide a greedy choice.
    assert!(
        want.min_logit_gap > 1e-3,
        "the fixture has a near-tie (gap {}); pick another seed",
        want.min_logit_gap
    );

    let reg = Registry::with_builtins().unwrap();
    let t: toml::Table = toml::from_str(&format!(
        "kind = \"qwen-local\"\nmodel_dir = \"{}\"\ndevice = \"cpu\"\ndtype = \"f32\"",
        dir.display()
    ))
    .unwrap();
    let (_, found) = vadf_qwen_local::check(&ctx(&reg, Path::new("test.toml")), &t).unwrap();
    assert_eq!(
        found.arch.as_str(),
        arch,
        "architecture read from config.json"
    );
    let vlm = reg
        .build_vlm(&ctx(&reg, Path::new("test.toml")), &t)
        .unwrap();
    let reply = rt()
        .block_on(
            vlm.chat(&VlmRequest {
                system: Some(system.into()),
                parts: frames
                    .into_iter()
                    .map(ContentPart::Image)
                    .chain([ContentPart::Text(text.into())])
                    .collect(),
                decoding: Decoding {
                    max_tokens: 16,
                    temperature: 0.0,
                    ..Decoding::default()
                },
            }),
        )
        .unwrap();
    let usage = reply.usage.unwrap();
    assert_eq!(
        usage.prompt_tokens, want.prompt_tokens,
        "same prompt tokens"
    );
    assert_eq!(usage.completion_tokens, want.completion_ids.len() as u64);
    assert_eq!(
        reply.text, want.text,
        "{arch}: mistral.rs vs transformers {want:?}"
    );
}
