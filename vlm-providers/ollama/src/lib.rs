//! # vadf-ollama
//!
//! A [`Vlm`] over Ollama's native `/api/chat` (plugin `ollama`): images as
//! raw base64 on the user message (preprocessed the paper's way by
//! [`vadf_vlm_common::preprocess`]), sampling under `options` (`temperature`,
//! `top_p`, `num_predict`, `seed`), `"stream": false`; the reply is
//! `message.content`, usage from `prompt_eval_count` / `eval_count`. HTTP,
//! retries, the response-size cap and usage accounting are
//! [`vadf_vlm_common`]'s.
#![warn(missing_docs)]

use std::sync::Arc;

use serde::Deserialize;
use serde_json::{json, Value};
use vadf_api::{
    async_trait, BuildContext, ContentPart, Result, TokenUsage, VadfError, Vlm, VlmReply,
    VlmRequest,
};
use vadf_vlm_common::config::{default_backoff_ms, default_max_backoff_ms, default_max_retries};
use vadf_vlm_common::{
    excerpt, preprocess, thin_images, HttpKeys, ImageOptions, JsonEndpoint, RetryPolicy,
    UsageCounter, UsageTotals, VlmCommonError,
};

/// Errors of the `ollama` provider.
#[derive(Debug, thiserror::Error)]
pub enum OllamaError {
    /// Transport, status, body or image failure.
    #[error(transparent)]
    Common(#[from] VlmCommonError),
    /// The reply JSON lacks `message.content`.
    #[error("reply from {url} has no message.content: {body}")]
    ReplyShape {
        /// The URL.
        url: String,
        /// The reply (an excerpt).
        body: String,
    },
}

impl From<OllamaError> for VadfError {
    fn from(e: OllamaError) -> Self {
        VadfError::plugin("vadf-ollama", e)
    }
}

fn default_base_url() -> String {
    "http://127.0.0.1:11434".into()
}
fn default_timeout() -> f64 {
    300.0
}

/// Config of the `ollama` plugin.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OllamaParams {
    /// Server root; `/api/chat` is appended.
    #[serde(default = "default_base_url")]
    pub base_url: String,
    /// Model tag (`qwen2.5vl:7b`).
    pub model: String,
    /// Per-request timeout in seconds (model loading can be slow).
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
    /// Most images per request; more are thinned uniformly, with a warning.
    #[serde(default)]
    pub max_images: Option<usize>,
    /// Ollama's `keep_alive` (e.g. `"5m"`), sent when set.
    #[serde(default)]
    pub keep_alive: Option<String>,
    /// Image preprocessing.
    #[serde(default)]
    pub image: ImageOptions,
}

impl OllamaParams {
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

fn check(ctx: &BuildContext, p: &OllamaParams) -> Result<()> {
    p.keys().check(ctx, "the model tag, e.g. `qwen2.5vl:7b`")
}

fn validate(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    let p: OllamaParams = ctx.parse(table)?;
    check(ctx, &p)
}

fn build(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn Vlm>> {
    let p: OllamaParams = ctx.parse(table)?;
    check(ctx, &p)?;
    Ok(Box::new(OllamaVlm::new(p)?))
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "ollama",
        description: "Ollama native /api/chat (raw base64 images, options, stream false)",
        validate,
        build: vadf_api::Constructor::Vlm(build),
    }
}

/// The `ollama` provider.
pub struct OllamaVlm {
    params: OllamaParams,
    endpoint: JsonEndpoint,
    usage: Arc<UsageCounter>,
}

impl OllamaVlm {
    /// Builds the provider.
    pub fn new(params: OllamaParams) -> Result<Self> {
        let endpoint = params
            .keys()
            .endpoint("/api/chat", None)
            .map_err(OllamaError::from)?;
        Ok(OllamaVlm {
            params,
            endpoint,
            usage: Arc::new(UsageCounter::default()),
        })
    }

    /// Usage totals so far.
    pub fn usage(&self) -> UsageTotals {
        self.usage.totals()
    }

    /// The shared usage counter.
    pub fn usage_counter(&self) -> Arc<UsageCounter> {
        self.usage.clone()
    }

    /// The JSON body this provider sends for `request`.
    pub fn request_body(&self, request: &VlmRequest) -> Result<Value> {
        let parts = thin_images(&request.parts, self.params.max_images, &self.describe());
        let mut text = Vec::new();
        let mut images = Vec::new();
        for p in parts {
            match p {
                ContentPart::Text(t) => text.push(t.as_str()),
                ContentPart::Image(f) => images.push(
                    preprocess::frame_png_base64(f, &self.params.image)
                        .map_err(OllamaError::from)?,
                ),
            }
        }
        let mut messages = Vec::new();
        if let Some(s) = &request.system {
            messages.push(json!({"role": "system", "content": s}));
        }
        let mut user = json!({"role": "user", "content": text.join("\n\n")});
        if !images.is_empty() {
            user["images"] = json!(images);
        }
        messages.push(user);
        let d = &request.decoding;
        let mut options = json!({
            "temperature": d.temperature,
            "top_p": d.top_p,
            "num_predict": d.max_tokens,
        });
        if let Some(seed) = d.seed {
            options["seed"] = json!(seed);
        }
        let mut body = json!({
            "model": self.params.model,
            "messages": messages,
            "stream": false,
            "options": options,
        });
        if let Some(k) = &self.params.keep_alive {
            body["keep_alive"] = json!(k);
        }
        Ok(body)
    }
}

#[async_trait]
impl Vlm for OllamaVlm {
    fn describe(&self) -> String {
        format!("ollama/{}", self.params.model)
    }

    async fn chat(&self, request: &VlmRequest) -> Result<VlmReply> {
        let body = self.request_body(request)?;
        let v = self
            .endpoint
            .post_json(&body, &self.usage)
            .await
            .map_err(OllamaError::from)?;
        let Some(text) = v["message"]["content"].as_str().map(str::to_string) else {
            self.usage.failure();
            return Err(OllamaError::ReplyShape {
                url: self.endpoint.url().to_string(),
                body: excerpt(&v.to_string()),
            }
            .into());
        };
        let usage = match (v["prompt_eval_count"].as_u64(), v["eval_count"].as_u64()) {
            (None, None) => None,
            (p, c) => Some(TokenUsage {
                prompt_tokens: p.unwrap_or(0),
                completion_tokens: c.unwrap_or(0),
            }),
        };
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
