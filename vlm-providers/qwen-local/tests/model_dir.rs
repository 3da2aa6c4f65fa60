//! Model-directory checks, config checks and prompt preparation: what runs
//! before (and without) the engine.
mod common;

use std::path::Path;

use common::ctx;

use serde_json::json;
use vadf_api::{ContentPart, Decoding, RgbFrame, VlmRequest};
use vadf_qwen_local::model_dir::{self, inspect, parse_meminfo};
use vadf_qwen_local::prompt::{self, IMAGE_PLACEHOLDER};
use vadf_qwen_local::{check, Arch, DTypeChoice, QwenLocalError};
use vadf_vlm_common::ImageOptions;

fn qwen2vl_config() -> serde_json::Value {
    json!({
        "architectures": ["Qwen2VLForConditionalGeneration"],
        "model_type": "qwen2_vl",
        "hidden_size": 64,
        "num_hidden_layers": 2,
        "vocab_size": 512,
        "torch_dtype": "bfloat16",
        "vision_config": {"depth": 2, "embed_dim": 32}
    })
}

/// A directory with every file present (weights are placeholders: nothing
/// here reads them).
fn complete_dir(config: serde_json::Value) -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    let w = |name: &str, text: String| std::fs::write(d.path().join(name), text).unwrap();
    w("config.json", config.to_string());
    w("tokenizer.json", "{}".into());
    w(
        "tokenizer_config.json",
        json!({"chat_template": "{{ messages }}", "eos_token": "<|im_end|>"}).to_string(),
    );
    w(
        "preprocessor_config.json",
        json!({"patch_size": 14}).to_string(),
    );
    std::fs::write(d.path().join("model.safetensors"), vec![0u8; 1000]).unwrap();
    d
}

fn err(dir: &Path) -> String {
    inspect(dir, None).unwrap_err().to_string()
}

#[test]
fn complete_directory_is_accepted_with_its_arch_and_size() {
    let d = complete_dir(qwen2vl_config());
    let m = inspect(d.path(), None).unwrap();
    assert_eq!(m.arch, Arch::Qwen2Vl);
    assert_eq!(m.weights.len(), 1);
    assert_eq!(m.weight_bytes, 1000);
    assert_eq!(m.stored_dtype.as_deref(), Some("bfloat16"));
    // bf16 weights loaded as f32 take twice the bytes; anything else the stored size.
    assert_eq!(model_dir::load_bytes(&m, DTypeChoice::F32), 2000);
    assert_eq!(model_dir::load_bytes(&m, DTypeChoice::Bf16), 1000);
    assert_eq!(model_dir::load_bytes(&m, DTypeChoice::Auto), 1000);
}

#[test]
fn qwen2_5_vl_and_model_type_only_configs_are_detected() {
    let mut c = qwen2vl_config();
    c["architectures"] = json!(["Qwen2_5_VLForConditionalGeneration"]);
    c["model_type"] = json!("qwen2_5_vl");
    let d = complete_dir(c);
    assert_eq!(inspect(d.path(), None).unwrap().arch, Arch::Qwen25Vl);

    let mut c = qwen2vl_config();
    c.as_object_mut().unwrap().remove("architectures");
    let d = complete_dir(c);
    assert_eq!(inspect(d.path(), None).unwrap().arch, Arch::Qwen2Vl);
}

#[test]
fn missing_directory_and_file_instead_of_directory_are_named() {
    let e = err(Path::new("/nonexistent/Qwen2-VL-7B-Instruct"));
    assert!(
        e.contains("/nonexistent/Qwen2-VL-7B-Instruct") && e.contains("cannot be read"),
        "{e}"
    );
    let d = complete_dir(qwen2vl_config());
    let e = err(&d.path().join("config.json"));
    assert!(e.contains("is a file, not a directory"), "{e}");
}

#[test]
fn each_missing_required_file_is_named() {
    for file in ["config.json", "tokenizer.json", "preprocessor_config.json"] {
        let d = complete_dir(qwen2vl_config());
        std::fs::remove_file(d.path().join(file)).unwrap();
        let e = err(d.path());
        assert!(
            e.contains("is incomplete") && e.contains(file),
            "{file}: {e}"
        );
    }
}

#[test]
fn missing_chat_template_is_named() {
    let d = complete_dir(qwen2vl_config());
    std::fs::remove_file(d.path().join("tokenizer_config.json")).unwrap();
    let e = err(d.path());
    assert!(
        e.contains("chat template") && e.contains("tokenizer_config.json"),
        "{e}"
    );

    // tokenizer_config.json without `chat_template` and no template file.
    let d = complete_dir(qwen2vl_config());
    std::fs::write(
        d.path().join("tokenizer_config.json"),
        "{\"eos_token\": \"x\"}",
    )
    .unwrap();
    let e = err(d.path());
    assert!(e.contains("has no `chat_template`"), "{e}");
    // ... is fine with chat_template.json beside it.
    std::fs::write(
        d.path().join("chat_template.json"),
        "{\"chat_template\": \"t\"}",
    )
    .unwrap();
    inspect(d.path(), None).unwrap();
}

#[test]
fn missing_weights_and_missing_shards_are_named() {
    let d = complete_dir(qwen2vl_config());
    std::fs::remove_file(d.path().join("model.safetensors")).unwrap();
    // A file the loader would not pick up does not count.
    std::fs::write(d.path().join("weights.safetensors"), "x").unwrap();
    let e = err(d.path());
    assert!(
        e.contains("model.safetensors") && e.contains("the weights"),
        "{e}"
    );

    let index = json!({"weight_map": {
        "model.embed_tokens.weight": "model-00001-of-00003.safetensors",
        "model.layers.0.mlp.up_proj.weight": "model-00002-of-00003.safetensors",
        "lm_head.weight": "model-00003-of-00003.safetensors"
    }});
    std::fs::write(
        d.path().join("model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    std::fs::write(d.path().join("model-00001-of-00003.safetensors"), "abc").unwrap();
    std::fs::write(d.path().join("model-00003-of-00003.safetensors"), "defg").unwrap();
    let e = err(d.path());
    assert!(
        e.contains("1 of 3 weight shards") && e.contains("model-00002-of-00003.safetensors"),
        "{e}"
    );
    std::fs::write(d.path().join("model-00002-of-00003.safetensors"), "hi").unwrap();
    let m = inspect(d.path(), None).unwrap();
    assert_eq!(m.weights.len(), 3);
    assert_eq!(m.weight_bytes, 9);
}

#[test]
fn unsupported_architecture_names_what_config_json_says() {
    let mut c = qwen2vl_config();
    c["architectures"] = json!(["LlavaForConditionalGeneration"]);
    c["model_type"] = json!("llava");
    let d = complete_dir(c);
    let e = err(d.path());
    assert!(
        e.contains("LlavaForConditionalGeneration")
            && e.contains("llava")
            && e.contains("config.json")
            && e.contains("Qwen2_5_VLForConditionalGeneration"),
        "{e}"
    );
    // The override must name a supported architecture, but skips detection.
    let m = inspect(d.path(), Some(Arch::Qwen2Vl)).unwrap();
    assert_eq!(m.arch, Arch::Qwen2Vl);
}

#[test]
fn vision_activation_spelt_the_transformers_way_is_refused_with_the_fix() {
    let mut c = qwen2vl_config();
    c["vision_config"]["hidden_act"] = json!("quick_gelu");
    let d = complete_dir(c.clone());
    let e = err(d.path());
    assert!(
        e.contains("vision_config.hidden_act = \"quick_gelu\"") && e.contains("remove the key"),
        "{e}"
    );
    // The spelling the loader reads, and the Hub's file (no key), pass.
    c["vision_config"]["hidden_act"] = json!("quickgelu");
    assert!(inspect(complete_dir(c).path(), None).is_ok());
}

#[test]
fn transformers5_nested_config_gets_a_layout_hint() {
    let c = json!({
        "architectures": ["Qwen2VLForConditionalGeneration"],
        "model_type": "qwen2_vl",
        "text_config": {"hidden_size": 64, "num_hidden_layers": 2, "vocab_size": 512},
        "vision_config": {"depth": 2}
    });
    let d = complete_dir(c);
    let e = err(d.path());
    assert!(
        e.contains("text_config") && e.contains("flat layout") && e.contains("hidden_size"),
        "{e}"
    );
}

#[test]
fn meminfo_is_parsed() {
    let text = "MemTotal:       24000000 kB\nMemFree:  100 kB\nMemAvailable:   18874368 kB\n";
    assert_eq!(parse_meminfo(text), Some(18874368 * 1024));
    assert_eq!(parse_meminfo("MemTotal: 1 kB\n"), None);
    assert!(model_dir::is_weight_name(
        "model-00002-of-00005.safetensors"
    ));
    assert!(!model_dir::is_weight_name("model-a-of-00005.safetensors"));
    assert!(!model_dir::is_weight_name("adapter.safetensors"));
}

fn frame(w: u32, h: u32, v: u8) -> RgbFrame {
    RgbFrame {
        width: w,
        height: h,
        data: vec![v; (w * h * 3) as usize],
    }
}

#[test]
fn prompt_places_one_placeholder_per_image_in_order() {
    let req = VlmRequest {
        system: Some("You plan robot tasks.".into()),
        parts: vec![
            ContentPart::Text("Frame 1:".into()),
            ContentPart::Image(frame(640, 480, 10)),
            ContentPart::Text("Frame 2:".into()),
            ContentPart::Image(frame(96, 96, 200)),
            ContentPart::Text("Which stage? <|image_pad|>".into()),
        ],
        decoding: Decoding::default(),
    };
    let p = prompt::build(&req, &ImageOptions::default(), None, "t").unwrap();
    assert_eq!(
        p.user,
        format!("Frame 1:{IMAGE_PLACEHOLDER}Frame 2:{IMAGE_PLACEHOLDER}Which stage? ")
    );
    assert_eq!(p.system.as_deref(), Some("You plan robot tasks."));
    assert_eq!(p.images.len(), 2);
    for img in &p.images {
        assert_eq!(img.dimensions(), (448, 448), "paper's 448x448 canvas");
    }
    // 640x480 is fitted to 448x336 and centre-padded: top rows are padding,
    // the middle is the image's value.
    let a = &p.images[0];
    assert_eq!(a.get_pixel(224, 224).0, [10, 10, 10]);
    assert_ne!(a.get_pixel(224, 5).0, [10, 10, 10]);
}

#[test]
fn prompt_thins_images_and_rejects_empty_and_bad_frames() {
    let parts: Vec<ContentPart> = (0..5)
        .map(|i| ContentPart::Image(frame(28, 28, i)))
        .collect();
    let req = VlmRequest {
        system: None,
        parts,
        decoding: Decoding::default(),
    };
    let p = prompt::build(&req, &ImageOptions::default(), Some(2), "t").unwrap();
    assert_eq!(p.images.len(), 2);
    assert_eq!(p.user.matches(IMAGE_PLACEHOLDER).count(), 2);
    // First and last kept.
    assert_eq!(p.images[0].get_pixel(224, 224).0, [0, 0, 0]);
    assert_eq!(p.images[1].get_pixel(224, 224).0, [4, 4, 4]);

    let empty = VlmRequest {
        system: None,
        parts: vec![],
        decoding: Decoding::default(),
    };
    let e = prompt::build(&empty, &ImageOptions::default(), None, "t").unwrap_err();
    assert!(matches!(e, QwenLocalError::Request(_)), "{e}");

    let bad = VlmRequest {
        system: None,
        parts: vec![ContentPart::Image(RgbFrame {
            width: 4,
            height: 4,
            data: vec![0; 5],
        })],
        decoding: Decoding::default(),
    };
    let e = prompt::build(&bad, &ImageOptions::default(), None, "t")
        .unwrap_err()
        .to_string();
    assert!(e.contains("image 0") && e.contains("48"), "{e}");
}

#[test]
fn config_is_checked_with_keys_named_and_paths_relative_to_the_config() {
    let d = complete_dir(qwen2vl_config());
    let reg = vadf_api::Registry::empty();
    // model_dir relative to the config file's folder.
    let cfg_file = d.path().parent().unwrap().join("plan.toml");
    let name = d.path().file_name().unwrap().to_str().unwrap();
    let t: toml::Table = toml::from_str(&format!(
        "model_dir = \"{name}\"\ndtype = \"bf16\"\nisq = \"q4k\"\nmax_images = 8"
    ))
    .unwrap();
    let (p, m) = check(&ctx(&reg, &cfg_file), &t).unwrap();
    assert_eq!(p.model_dir, d.path().parent().unwrap().join(name));
    assert_eq!(m.arch, Arch::Qwen2Vl);
    assert_eq!(p.image, ImageOptions::default());

    let bad = |extra: &str| {
        let t: toml::Table = toml::from_str(&format!("model_dir = \"{name}\"\n{extra}")).unwrap();
        check(&ctx(&reg, &cfg_file), &t).unwrap_err().to_string()
    };
    let e = bad("isq = \"Q3_X\"");
    assert!(
        e.contains("scheduler.oracle.vlm.isq") && e.contains("Q4K"),
        "{e}"
    );
    let e = bad("arch = \"llava\"");
    assert!(
        e.contains("scheduler.oracle.vlm.arch") && e.contains("qwen2_5_vl"),
        "{e}"
    );
    let e = bad("dtype = \"int3\"");
    assert!(e.contains("dtype"), "{e}");
    let e = bad("max_images = 0");
    assert!(e.contains("max_images"), "{e}");
    let e = bad("temperature = 0.1");
    assert!(e.contains("temperature"), "{e}");
    if !cfg!(feature = "cuda") {
        let e = bad("device = \"cuda\"");
        assert!(
            e.contains("scheduler.oracle.vlm.device") && e.contains("cuda"),
            "{e}"
        );
    }
    let t: toml::Table = toml::from_str("model_dir = \"no-such-model\"").unwrap();
    let e = check(&ctx(&reg, &cfg_file), &t).unwrap_err().to_string();
    assert!(
        e.contains("scheduler.oracle.vlm.model_dir") && e.contains("no-such-model"),
        "{e}"
    );
}
