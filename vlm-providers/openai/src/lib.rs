//! # vadf-openai
//!
//! A [`Vlm`] over the OpenAI-compatible `/v1/chat/completions` API as vLLM,
//! SGLang, llama.cpp server, LM Studio and DashScope's compatible mode serve
//! it (plugin `openai`). Images are preprocessed the paper's way
//! ([`vadf_vlm_common::preprocess`]) and sent as `data:image/png;base64,...`
//! URLs; HTTP, retries, the response-size cap and usage accounting are
//! [`vadf_vlm_common`]'s too.
#![warn(missing_docs)]

use std::sync::Arc;

use serde::Deserialize;
use serde_json::{json, Value};
use vadf_api::{
    async_trait, BuildContext, ContentPart, Result, TokenUsage, VadfError, Vlm, VlmReply,
    VlmRequest,
};
use vadf_vlm_common::config::{
    default_backoff_ms, default_max_backoff_ms, default_max_retries, key_transport,
};
use vadf_vlm_common::{
    api_key_from_env, excerpt, preprocess, thin_images, HttpKeys, ImageOptions, JsonEndpoint,
    RetryPolicy, UsageCounter, UsageTotals, VlmCommonError,
};

/// Errors of the `openai` provider.
#[derive(Debug, thiserror::Error)]
pub enum OpenAiError {
    /// Transport, status, body or image failure.
    #[error(transparent)]
    Common(#[from] VlmCommonError),
    /// The reply JSON lacks what the wire format promises.
    #[error("reply from {url} has no {what}: {body}")]
    ReplyShape {
        /// The URL.
        url: String,
        /// The missing field, e.g. `choices[0].message.content`.
        what: String,
        /// The reply (an excerpt).
        body: String,
    },
}

impl From<OpenAiError> for VadfError {
    fn from(e: OpenAiError) -> Self {
        VadfError::plugin("vadf-openai", e)
    }
}

fn default_base_url() -> String {
    "http://127.0.0.1:8000/v1".into()
}
fn default_timeout() -> f64 {
    120.0
}

/// Config of the `openai` plugin.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenAiParams {
    /// API root including `/v1`; `/chat/completions` is appended.
    #[serde(default = "default_base_url")]
    pub base_url: String,
    /// Model name the server serves (`Qwen/Qwen2-VL-7B-Instruct`).
    pub model: String,
    /// Environment variable holding the API key, sent as `Authorization: Bearer`.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Per-request timeout in seconds.
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
    /// Retries after the first attempt (connect errors, timeouts, 429, 5xx).
    #[serde(default = "default_max_retries")]
    pub max_retries: u32,
    /// First back-off wait; doubles per retry.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Upper bound of one back-off wait.
    #[serde(default = "default_max_backoff_ms")]
    pub max_backoff_ms: u64,
    /// Most images per request (vLLM's `--limit-mm-per-prompt`); more are
    /// thinned uniformly (first and last kept), with a warning.
    #[serde(default)]
    pub max_images: Option<usize>,
    /// Image preprocessing.
    #[serde(default)]
    pub image: ImageOptions,
}

impl OpenAiParams {
    /// The keys shared with the other HTTP providers.
    pub fn keys(&self) -> HttpKeys<'_> {
        HttpKeys {
            base_url: &self.base_url,
            model: &self.model,
            timeout_s: self.timeout_s,
            retry: RetryPolicy {
                max_retries: self.max_retries,
                backoff_ms: self.backoff_ms,
                max_backoff_ms: self.max_backoff_ms,
            },
            max_images: self.max_images,
            image: &self.image,
        }
    }
}

fn validate(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    let p: OpenAiParams = ctx.parse(table)?;
    check_params(ctx, &p)
}

fn check_params(ctx: &BuildContext, p: &OpenAiParams) -> Result<()> {
    p.keys().check(ctx, "the served model")?;
    if let Some(var) = &p.api_key_env {
        p.keys().check_key_transport(ctx, "api_key_env")?;
        api_key_from_env(var).map_err(|m| ctx.config_error("api_key_env", m))?;
    }
    Ok(())
}

fn build(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn Vlm>> {
    let p: OpenAiParams = ctx.parse(table)?;
    check_params(ctx, &p)?;
    Ok(Box::new(OpenAiVlm::new(p)?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "openai",
        description: "OpenAI-compatible /v1/chat/completions (vLLM, SGLang, llama.cpp server, LM Studio, DashScope)",
        validate,
        build: vadf_api::Constructor::Vlm(build),
    }
}

/// The `openai` provider.
pub struct OpenAiVlm {
    params: OpenAiParams,
    endpoint: JsonEndpoint,
    usage: Arc<UsageCounter>,
}

impl OpenAiVlm {
    /// Builds the provider; reads the API key from `api_key_env` now.
    pub fn new(params: OpenAiParams) -> Result<Self> {
        let api_key = match &params.api_key_env {
            Some(var) => {
                let bad = |m| VadfError::invalid("openai.api_key_env", m);
                key_transport(&params.base_url).map_err(bad)?;
                Some(api_key_from_env(var).map_err(bad)?)
            }
            None => None,
        };
        let endpoint = params
            .keys()
            .endpoint("/chat/completions", api_key)
            .map_err(OpenAiError::from)?;
        Ok(OpenAiVlm {
            params,
            endpoint,
            usage: Arc::new(UsageCounter::default()),
        })
    }

    /// Usage totals so far (requests, failures, retries, tokens).
    pub fn usage(&self) -> UsageTotals {
        self.usage.totals()
    }

    /// The shared usage counter (stays readable after the provider is boxed).
    pub fn usage_counter(&self) -> Arc<UsageCounter> {
        self.usage.clone()
    }

    /// The JSON body this provider sends for `request`.
    pub fn request_body(&self, request: &VlmRequest) -> Result<Value> {
        let parts = thin_images(&request.parts, self.params.max_images, &self.describe());
        let mut content = Vec::with_capacity(parts.len());
        for p in parts {
            match p {
                ContentPart::Text(t) => content.push(json!({"type": "text", "text": t})),
                ContentPart::Image(f) => {
                    let b64 = preprocess::frame_png_base64(f, &self.params.image)
                        .map_err(OpenAiError::from)?;
                    content.push(json!({
                        "type": "image_url",
                        "image_url": {"url": format!("data:image/png;base64,{b64}")}
                    }));
                }
            }
        }
        let mut messages = Vec::new();
        if let Some(s) = &request.system {
            messages.push(json!({"role": "system", "content": s}));
        }
        messages.push(json!({"role": "user", "content": content}));
        let d = &request.decoding;
        let mut body = json!({
            "model": self.params.model,
            "messages": messages,
            "temperature": d.temperature,
            "top_p": d.top_p,
            "max_tokens": d.max_tokens,
            "stream": false,
        });
        if let Some(seed) = d.seed {
            body["seed"] = json!(seed);
        }
        Ok(body)
    }
}

fn reply_text(v: &Value) -> Option<String> {
    let c = &v["choices"][0]["message"]["content"];
    match c {
        Value::String(s) => Some(s.clone()),
        // Some servers return content as a list of parts.
        Value::Array(parts) => Some(
            parts
                .iter()
                .filter_map(|p| p["text"].as_str())
                .collect::<Vec<_>>()
                .join(""),
        ),
        _ => None,
    }
}

#[async_trait]
impl Vlm for OpenAiVlm {
    fn describe(&self) -> String {
        format!("openai/{}", self.params.model)
    }

    async fn chat(&self, request: &VlmRequest) -> Result<VlmReply> {
        let body = self.request_body(request)?;
        let v = self
            .endpoint
            .post_json(&body, &self.usage)
            .await
            .map_err(OpenAiError::from)?;
        let Some(text) = reply_text(&v) else {
            self.usage.failure();
            return Err(OpenAiError::ReplyShape {
                url: self.endpoint.url().to_string(),
                what: "choices[0].message.content".into(),
                body: excerpt(&v.to_string()),
            }
            .into());
        };
        let usage = v.get("usage").map(|u| TokenUsage {
            prompt_tokens: u["prompt_tokens"].as_u64().unwrap_or(0),
            completion_tokens: u["completion_tokens"].as_u64().unwrap_or(0),
        });
        self.usage.success(usage);
        tracing::debug!(
            target: "vadf::vlm",
            "{}: reply of {} chars; usage so far: {}",
            self.describe(),
            text.len(),
            self.usage.totals()
        );
        Ok(VlmReply { text, usage })
    }
}
