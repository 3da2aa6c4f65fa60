//! The `openai` provider against the loopback VLM test double.
use vadf_api::{ContentPart, Decoding, Registry, RgbFrame, Vlm, VlmRequest};
use vadf_openai::{OpenAiParams, OpenAiVlm};
use vadf_test_double::{
    openai_images, openai_text, png_size, refused_url, Scripted, VlmTestDouble, Wire,
};
use vadf_vlm_common::ImageOptions;

fn params(base_url: String) -> OpenAiParams {
    OpenAiParams {
        base_url,
        model: "qwen2-vl-7b".into(),
        api_key_env: None,
        timeout_s: 10.0,
        max_retries: 2,
        backoff_ms: 1,
        max_backoff_ms: 5,
        max_images: None,
        image: ImageOptions::default(),
    }
}

fn frame(w: u32, h: u32, v: u8) -> RgbFrame {
    RgbFrame::new(w, h, vec![v; (w * h * 3) as usize]).unwrap()
}

fn request(n_images: usize) -> VlmRequest {
    let mut parts = Vec::new();
    for i in 0..n_images {
        parts.push(ContentPart::Image(frame(96, 64, i as u8 * 10)));
    }
    parts.push(ContentPart::Text("which stage?".into()));
    VlmRequest {
        system: Some("you are a robot".into()),
        parts,
        decoding: Decoding {
            seed: Some(7),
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
fn request_carries_images_parameters_and_prompts() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([Scripted::TextWithUsage("reach: 0.9".into(), 100, 5)]);
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    let reply = rt().block_on(vlm.chat(&request(3))).unwrap();
    assert_eq!(reply.text, "reach: 0.9");
    assert_eq!(reply.usage.unwrap().prompt_tokens, 100);
    let reqs = d.requests();
    assert_eq!(reqs.len(), 1);
    let r = &reqs[0];
    assert_eq!(r["model"], "qwen2-vl-7b");
    assert_eq!(r["stream"], false);
    assert!((r["temperature"].as_f64().unwrap() - 0.1).abs() < 1e-6);
    assert!((r["top_p"].as_f64().unwrap() - 0.7).abs() < 1e-6);
    assert_eq!(r["max_tokens"], 1024);
    assert_eq!(r["seed"], 7);
    assert_eq!(r["messages"][0]["role"], "system");
    assert_eq!(r["messages"][1]["role"], "user");
    let text = openai_text(r);
    assert!(text.contains("you are a robot") && text.contains("which stage?"));
    let imgs = openai_images(r);
    assert_eq!(imgs.len(), 3);
    for u in &imgs {
        assert!(u.starts_with("data:image/png;base64,"));
        assert_eq!(png_size(u).unwrap(), (448, 448));
    }
    // Order: images first, then the text part.
    assert_eq!(r["messages"][1]["content"][3]["type"], "text");
    let t = vlm.usage();
    assert_eq!(
        (t.requests, t.prompt_tokens, t.completion_tokens),
        (1, 100, 5)
    );
}

#[test]
fn api_key_is_sent_as_bearer() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([Scripted::text("ok")]);
    std::env::set_var("VADF_TEST_OPENAI_KEY", "sk-test-123");
    let mut p = params(d.base_url());
    p.api_key_env = Some("VADF_TEST_OPENAI_KEY".into());
    let vlm = OpenAiVlm::new(p).unwrap();
    rt().block_on(vlm.chat(&request(0))).unwrap();
    let h = &d.headers()[0];
    assert!(h
        .iter()
        .any(|(k, v)| k == "authorization" && v == "Bearer sk-test-123"));
}

#[test]
fn missing_api_key_env_is_a_clear_error() {
    let mut p = params("http://127.0.0.1:1/v1".into());
    p.api_key_env = Some("VADF_TEST_SURELY_UNSET_KEY".into());
    let e = OpenAiVlm::new(p).err().unwrap().to_string();
    assert!(
        e.contains("VADF_TEST_SURELY_UNSET_KEY") && e.contains("not set"),
        "{e}"
    );
}

#[test]
fn max_images_thins_uniformly() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([Scripted::text("ok")]);
    let mut p = params(d.base_url());
    p.max_images = Some(2);
    let vlm = OpenAiVlm::new(p).unwrap();
    rt().block_on(vlm.chat(&request(5))).unwrap();
    assert_eq!(openai_images(&d.requests()[0]).len(), 2);
}

#[test]
fn http_500_is_retried_then_succeeds() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([
        Scripted::Status(500, "boom".into()),
        Scripted::Status(503, "busy".into()),
        Scripted::text("fine"),
    ]);
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    let r = rt().block_on(vlm.chat(&request(1))).unwrap();
    assert_eq!(r.text, "fine");
    assert_eq!(d.requests().len(), 3);
    assert_eq!(vlm.usage().retries, 2);
}

#[test]
fn http_500_forever_is_retried_then_an_error() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.set_fallback(Scripted::Status(500, "internal".into()));
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(1)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("HTTP 500"), "{e}");
    assert_eq!(d.requests().len(), 3, "1 attempt + max_retries 2");
    assert_eq!(vlm.usage().failures, 1);
}

#[test]
fn http_4xx_is_not_retried() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.set_fallback(Scripted::Status(400, "bad request: too many images".into()));
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(1)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("HTTP 400") && e.contains("too many images"),
        "{e}"
    );
    assert_eq!(d.requests().len(), 1);
}

#[test]
fn http_429_is_retried() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([
        Scripted::Status(429, "slow down".into()),
        Scripted::text("ok"),
    ]);
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    assert_eq!(rt().block_on(vlm.chat(&request(0))).unwrap().text, "ok");
    assert_eq!(d.requests().len(), 2);
}

#[test]
fn connection_refused_is_retried_then_a_clear_error() {
    let vlm = OpenAiVlm::new(params(format!("{}/v1", refused_url()))).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("cannot connect"), "{e}");
    assert_eq!(vlm.usage().retries, 2);
}

#[test]
fn slow_reply_times_out() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.set_fallback(Scripted::delayed(5_000, Scripted::text("late")));
    let mut p = params(d.base_url());
    p.timeout_s = 0.2;
    p.max_retries = 0;
    let vlm = OpenAiVlm::new(p).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no reply") && e.contains("timeout_s"), "{e}");
}

#[test]
fn malformed_envelope_is_an_error() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    d.push([
        Scripted::RawBody("{\"choices\": []}".into()),
        Scripted::RawBody("<html>gateway</html>".into()),
    ]);
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    let e1 = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e1.contains("choices[0].message.content"), "{e1}");
    let e2 = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e2.contains("not JSON"), "{e2}");
}

fn context(reg: &Registry) -> vadf_api::BuildContext<'_> {
    vadf_api::BuildContext {
        registry: reg,
        policy: vadf_api::PolicyDims {
            state_dim: 2,
            action_dim: 2,
            horizon: 16,
            n_obs_steps: 2,
            n_action_steps: 8,
            image_size: None,
            n_points: None,
            state_indices: None,
        },
        device: vadf_api::tch::Device::Cpu,
        file: "test.toml".into(),
        key: "oracle.vlm".into(),
        seed: 0,
    }
}

#[test]
fn registry_builds_and_validates() {
    let reg = Registry::with_builtins().unwrap();
    let ctx = context(&reg);
    let t: toml::Table =
        toml::from_str("kind = \"openai\"\nmodel = \"m\"\nmax_images = 4").unwrap();
    let v = reg.build_vlm(&ctx, &t).unwrap();
    assert_eq!(v.describe(), "openai/m");
    let bad: toml::Table = toml::from_str("kind = \"openai\"\nmodel = \"m\"\ntimeout = 3").unwrap();
    let e = reg
        .validate(&ctx, vadf_api::PluginKind::Vlm, &bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("test.toml") && e.contains("timeout"), "{e}");
    let bad: toml::Table =
        toml::from_str("kind = \"openai\"\nmodel = \"m\"\nbase_url = \"ftp://x\"").unwrap();
    let e = reg
        .validate(&ctx, vadf_api::PluginKind::Vlm, &bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("oracle.vlm.base_url"), "{e}");
}

#[test]
fn reply_shape_error_cuts_multi_byte_text_on_a_character() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    let v = serde_json::json!({
        "choices": [{"message": {"content": 5}}],
        "note": format!("x{}", "阶段".repeat(200)),
    });
    let body = v.to_string();
    assert!(
        !body.is_char_boundary(500),
        "the cut must fall inside a character"
    );
    d.push([Scripted::RawBody(body.clone())]);
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("choices[0].message.content") && e.contains(&format!("({} bytes)", body.len())),
        "{e}"
    );
}

#[test]
fn oversized_reply_is_refused() {
    let d = VlmTestDouble::start(Wire::OpenAi);
    let text = "a".repeat(vadf_vlm_common::http::MAX_RESPONSE_BYTES);
    d.push([Scripted::text(text)]);
    let vlm = OpenAiVlm::new(params(d.base_url())).unwrap();
    let e = rt()
        .block_on(vlm.chat(&request(0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("more than 8388608 bytes"), "{e}");
    assert_eq!(d.requests().len(), 1, "not retried");
    assert_eq!(vlm.usage().failures, 1);
}

#[test]
fn an_api_key_over_plain_http_to_another_host_is_refused() {
    std::env::set_var("VADF_TEST_OPENAI_TRANSPORT_KEY", "sk-test-456");
    let reg = Registry::with_builtins().unwrap();
    let ctx = context(&reg);
    let table = |url: &str| -> toml::Table {
        toml::from_str(&format!(
            "kind = \"openai\"\nmodel = \"m\"\nbase_url = \"{url}\"\napi_key_env = \"VADF_TEST_OPENAI_TRANSPORT_KEY\""
        ))
        .unwrap()
    };
    let e = reg
        .validate(
            &ctx,
            vadf_api::PluginKind::Vlm,
            &table("http://vlm.example.com/v1"),
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("oracle.vlm.api_key_env") && e.contains("use https") && e.contains("loopback"),
        "{e}"
    );
    for ok in [
        "https://vlm.example.com/v1",
        "http://127.0.0.1:8000/v1",
        "http://localhost:8000/v1",
        "http://[::1]:8000/v1",
    ] {
        reg.validate(&ctx, vadf_api::PluginKind::Vlm, &table(ok))
            .unwrap_or_else(|e| panic!("{ok}: {e}"));
    }
    // Without a key, plain http anywhere is the user's business.
    let no_key: toml::Table = toml::from_str(
        "kind = \"openai\"\nmodel = \"m\"\nbase_url = \"http://vlm.example.com/v1\"",
    )
    .unwrap();
    reg.validate(&ctx, vadf_api::PluginKind::Vlm, &no_key)
        .unwrap();
    // The provider built directly refuses it too.
    let mut p = params("http://10.1.2.3:8000/v1".into());
    p.api_key_env = Some("VADF_TEST_OPENAI_TRANSPORT_KEY".into());
    let e = OpenAiVlm::new(p).err().unwrap().to_string();
    assert!(e.contains("use https"), "{e}");
}
