//! # vadf-openai
//!
//! A [`Vlm`] over the OpenAI-compatible `/v1/chat/completions` API as vLLM,
//! SGLang, llama.cpp server, LM Studio and DashScope's compatible mode serve
//! it (plugin `openai`). Images are preprocessed the paper's way
//! ([`preprocess`]) and sent as `data:image/png;base64,...` URLs.
//!
//! The [`preprocess`] and [`http`] modules are shared with the other HTTP
//! providers (`vadf-ollama`).
#![warn(missing_docs)]

use std::sync::Arc;

use serde::Deserialize;
use serde_json::{json, Value};
use vadf_api::{
    async_trait, BuildContext, ContentPart, Result, TokenUsage, VadfError, Vlm, VlmReply,
    VlmRequest,
};

pub mod http;
pub mod preprocess;

pub use http::{HttpError, RetryPolicy, UsageCounter, UsageTotals};
pub use preprocess::ImageOptions;

/// Errors of the HTTP VLM providers.
#[derive(Debug, thiserror::Error)]
pub enum OpenAiError {
    /// Transport or status failure.
    #[error(transparent)]
    Http(#[from] HttpError),
    /// An image could not be prepared.
    #[error("image preprocessing: {0}")]
    Image(String),
    /// The reply JSON lacks what the wire format promises.
    #[error("reply from {url} has no {what}: {body}")]
    ReplyShape {
        /// The URL.
        url: String,
        /// The missing field, e.g. `choices[0].message.content`.
        what: String,
        /// The reply (truncated).
        body: String,
    },
    /// The request cannot be sent as it is.
    #[error("request: {0}")]
    Request(String),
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
fn default_retries() -> u32 {
    3
}
fn default_backoff() -> u64 {
    500
}
fn default_max_backoff() -> u64 {
    8000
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
    #[serde(default = "default_retries")]
    pub max_retries: u32,
    /// First back-off wait; doubles per retry.
    #[serde(default = "default_backoff")]
    pub backoff_ms: u64,
    /// Upper bound of one back-off wait.
    #[serde(default = "default_max_backoff")]
    pub max_backoff_ms: u64,
    /// Most images per request (vLLM's `--limit-mm-per-prompt`); more are
    /// thinned uniformly (first and last kept), with a warning.
    #[serde(default)]
    pub max_images: Option<usize>,
    /// Image preprocessing.
    #[serde(default)]
    pub image: ImageOptions,
}

/// Checks what is shared by the HTTP providers; messages name the key.
pub fn check_common(
    ctx: &BuildContext,
    base_url: &str,
    timeout_s: f64,
    max_retries: u32,
    max_images: Option<usize>,
    image: &ImageOptions,
) -> Result<()> {
    let url = reqwest::Url::parse(base_url)
        .map_err(|e| ctx.config_error("base_url", format!("`{base_url}` is not a URL: {e}")))?;
    if !matches!(url.scheme(), "http" | "https") {
        return Err(ctx.config_error(
            "base_url",
            format!(
                "scheme `{}` is not supported; use http or https",
                url.scheme()
            ),
        ));
    }
    if !(timeout_s.is_finite() && timeout_s > 0.0 && timeout_s <= 3600.0) {
        return Err(ctx.config_error(
            "timeout_s",
            format!("{timeout_s} is out of range; valid: > 0 ..= 3600"),
        ));
    }
    ctx.check_range("max_retries", max_retries, 0, 20)?;
    if let Some(m) = max_images {
        ctx.check_range("max_images", m, 1, 1024)?;
    }
    image.check().map_err(|m| ctx.config_error("image", m))
}

fn validate(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    let p: OpenAiParams = ctx.parse(table)?;
    check_params(ctx, &p)
}

fn check_params(ctx: &BuildContext, p: &OpenAiParams) -> Result<()> {
    check_common(
        ctx,
        &p.base_url,
        p.timeout_s,
        p.max_retries,
        p.max_images,
        &p.image,
    )?;
    if p.model.trim().is_empty() {
        return Err(ctx.config_error("model", "must name the served model"));
    }
    if let Some(var) = &p.api_key_env {
        http::api_key_from_env(var).map_err(|m| ctx.config_error("api_key_env", m))?;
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
    url: String,
    api_key: Option<String>,
    client: reqwest::Client,
    usage: Arc<UsageCounter>,
}

impl OpenAiVlm {
    /// Builds the provider; reads the API key from `api_key_env` now.
    pub fn new(params: OpenAiParams) -> Result<Self> {
        let api_key = match &params.api_key_env {
            Some(var) => Some(
                http::api_key_from_env(var)
                    .map_err(|m| VadfError::invalid("openai.api_key_env", m))?,
            ),
            None => None,
        };
        let client = http::client(params.timeout_s).map_err(OpenAiError::from)?;
        let url = format!("{}/chat/completions", params.base_url.trim_end_matches('/'));
        Ok(OpenAiVlm {
            params,
            url,
            api_key,
            client,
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
                    let b64 = preprocess::frame_png_base64(f, &self.params.image)?;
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

/// Drops images beyond `max` uniformly (first and last kept), logging a warning.
pub fn thin_images<'a>(
    parts: &'a [ContentPart],
    max: Option<usize>,
    who: &str,
) -> Vec<&'a ContentPart> {
    let n_img = parts
        .iter()
        .filter(|p| matches!(p, ContentPart::Image(_)))
        .count();
    let Some(max) = max.filter(|&m| n_img > m) else {
        return parts.iter().collect();
    };
    let keep = preprocess::uniform_subset(n_img, max);
    tracing::warn!(
        target: "vadf::vlm",
        "{who}: request has {n_img} images but max_images = {max}; sending images {keep:?} (oldest first)"
    );
    let mut i = 0;
    parts
        .iter()
        .filter(|p| match p {
            ContentPart::Image(_) => {
                let k = keep.contains(&i);
                i += 1;
                k
            }
            ContentPart::Text(_) => true,
        })
        .collect()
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
        let policy = RetryPolicy {
            max_retries: self.params.max_retries,
            backoff_ms: self.params.backoff_ms,
            max_backoff_ms: self.params.max_backoff_ms,
        };
        let v = http::post_json(
            &self.client,
            &self.url,
            self.api_key.as_deref(),
            &body,
            policy,
            self.params.timeout_s,
            &self.usage,
        )
        .await
        .map_err(OpenAiError::from)?;
        let Some(text) = reply_text(&v) else {
            self.usage.failure();
            let mut s = v.to_string();
            s.truncate(500);
            return Err(OpenAiError::ReplyShape {
                url: self.url.clone(),
                what: "choices[0].message.content".into(),
                body: s,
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
