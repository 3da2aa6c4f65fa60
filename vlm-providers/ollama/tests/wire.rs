//! The `ollama` provider against the loopback VLM test double.
use vadf_api::{ContentPart, Decoding, RgbFrame, Vlm, VlmRequest};
use vadf_ollama::{OllamaParams, OllamaVlm};
use vadf_test_double::{png_size, refused_url, Scripted, VlmTestDouble, Wire};
use vadf_vlm_common::ImageOptions;

fn params(base_url: String) -> OllamaParams {
    OllamaParams {
        base_url,
        model: "qwen2.5vl:7b".into(),
        timeout_s: 10.0,
        max_retries: 2,
        backoff_ms: 1,
        max_backoff_ms: 5,
        max_images: None,
        keep_alive: None,
        image: ImageOptions::default(),
    }
}

fn request(n_images: usize) -> VlmRequest {
    let mut parts = Vec::new();
    for _ in 0..n_images {
        parts.push(ContentPart::Image(
            RgbFrame::new(120, 80, vec![77; 120 * 80 * 3]).unwrap(),
        ));
    }
    parts.push(ContentPart::Text("which stage?".into()));
    VlmRequest {
        system: Some("you are a robot".into()),
        parts,
        decoding: Decoding {
            seed: Some(3),
            ..Decoding::default()
        },
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

#[test]
fn request_carries_raw_base64_images_options_and_prompts() {
    let d = VlmTestDouble::start(Wire::Ollama);
    d.push([Scripted::TextWithUsage("grasp: 1.0".into(), 321, 4)]);
    let vlm = OllamaVlm::new(params(d.base_url())).unwrap();
    let r = rt().block_on(vlm.chat(&request(2))).unwrap();
    assert_eq!(r.text, "grasp: 1.0");
    let u = r.usage.unwrap();
    assert_eq!((u.prompt_tokens, u.completion_tokens), (321, 4));
    let req = &d.requests()[0];
    assert_eq!(req["model"], "qwen2.5vl:7b");
    assert_eq!(req["stream"], false);
    let o = &req["options"];
    assert!((o["temperature"].as_f64().unwrap() - 0.1).abs() < 1e-6);
    assert!((o["top_p"].as_f64().unwrap() - 0.7).abs() < 1e-6);
    assert_eq!(o["num_predict"], 1024);
    assert_eq!(o["seed"], 3);
    assert_eq!(req["messages"][0]["role"], "system");
    assert_eq!(req["messages"][0]["content"], "you are a robot");
    let user = &req["messages"][1];
    assert_eq!(user["content"], "which stage?");
    let imgs = user["images"].as_array().unwrap();
    assert_eq!(imgs.len(), 2);
    for i in imgs {
        let s = i.as_str().unwrap();
        assert!(!s.starts_with("data:"), "ollama wants raw base64");
        assert_eq!(png_size(s).unwrap(), (448, 448));
    }
    assert_eq!(vlm.usage().prompt_tokens, 321);
}

#[test]
fn http_500_retried_then_error_and_refused() {
    let d = VlmTestDouble::start(Wire::Ollama);
    d.set_fallback(Scripted::Status(500, "model crashed".into()));
    let vlm = OllamaVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("HTTP 500") && e.contains("model crashed"), "{e}");
    assert_eq!(d.requests().len(), 3);

    let vlm = OllamaVlm::new(params(refused_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("cannot connect"), "{e}");
}

#[test]
fn http_404_model_missing_is_not_retried() {
    let d = VlmTestDouble::start(Wire::Ollama);
    d.set_fallback(Scripted::Status(
        404,
        "model 'x' not found, try pulling it first".into(),
    ));
    let vlm = OllamaVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("404") && e.contains("pulling"), "{e}");
    assert_eq!(d.requests().len(), 1);
}

#[test]
fn reply_without_message_is_an_error() {
    let d = VlmTestDouble::start(Wire::Ollama);
    d.push([Scripted::RawBody("{\"error\": \"oops\"}".into())]);
    let vlm = OllamaVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("message.content"), "{e}");
}

#[test]
fn reply_shape_error_cuts_multi_byte_text_on_a_character() {
    let d = VlmTestDouble::start(Wire::Ollama);
    let body = serde_json::json!({"error": format!("xy{}", "模型未加载".repeat(60))}).to_string();
    assert!(
        !body.is_char_boundary(500),
        "the cut must fall inside a character"
    );
    d.push([Scripted::RawBody(body.clone())]);
    let vlm = OllamaVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("message.content") && e.contains(&format!("({} bytes)", body.len())),
        "{e}"
    );
}

#[test]
fn oversized_reply_is_refused() {
    let d = VlmTestDouble::start(Wire::Ollama);
    let text = "a".repeat(vadf_vlm_common::http::MAX_RESPONSE_BYTES);
    d.push([Scripted::text(text)]);
    let vlm = OllamaVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("more than 8388608 bytes"), "{e}");
    assert_eq!(d.requests().len(), 1, "not retried");
}
