//! The HTTP part every VLM provider shares: a client with a timeout, a JSON
//! POST retried per a [`RetryPolicy`], and a body read that refuses more
//! than a cap instead of buffering whatever the server sends.
use std::time::Duration;

use serde_json::Value;

use crate::excerpt::excerpt;
use crate::{with_retries, RetryPolicy, UsageCounter, VlmCommonError};

/// The most bytes of a reply body read: far above any VLM reply (replies are
/// text of at most `max_tokens` tokens), far below what would hurt memory.
pub const MAX_RESPONSE_BYTES: usize = 8 << 20;

/// One chat endpoint: the URL, the optional bearer key, the timeout and the
/// retry policy, over one client. (No `Debug`: it holds the API key.)
#[derive(Clone)]
pub struct JsonEndpoint {
    client: reqwest::Client,
    url: String,
    bearer: Option<String>,
    timeout_s: f64,
    policy: RetryPolicy,
    max_response_bytes: usize,
}

impl JsonEndpoint {
    /// An endpoint at `url`. The client has a request timeout of `timeout_s`
    /// and no idle connection pool (it is used from several runtimes; a pooled
    /// connection from a runtime that has ended would fail the next call).
    pub fn new(
        url: String,
        bearer: Option<String>,
        timeout_s: f64,
        policy: RetryPolicy,
    ) -> Result<Self, VlmCommonError> {
        let client = reqwest::Client::builder()
            .timeout(Duration::from_secs_f64(timeout_s))
            .pool_max_idle_per_host(0)
            .build()
            .map_err(|e| VlmCommonError::Other {
                url: url.clone(),
                message: e.to_string(),
            })?;
        Ok(JsonEndpoint {
            client,
            url,
            bearer,
            timeout_s,
            policy,
            max_response_bytes: MAX_RESPONSE_BYTES,
        })
    }

    /// The same endpoint with another response-size cap (default
    /// [`MAX_RESPONSE_BYTES`]).
    pub fn with_max_response_bytes(mut self, limit: usize) -> Self {
        self.max_response_bytes = limit;
        self
    }

    /// The URL requests go to.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// POSTs `body` as JSON and parses the JSON reply, retrying per the
    /// policy (every retry logged at `warn`, counted in `usage`).
    pub async fn post_json(
        &self,
        body: &Value,
        usage: &UsageCounter,
    ) -> Result<Value, VlmCommonError> {
        with_retries(self.policy, usage, || self.post_once(body)).await
    }

    fn transport_error(&self, e: reqwest::Error) -> VlmCommonError {
        let url = self.url.clone();
        if e.is_timeout() {
            VlmCommonError::Timeout {
                url,
                timeout_s: self.timeout_s,
            }
        } else if e.is_connect() {
            VlmCommonError::Connect {
                url,
                message: std::error::Error::source(&e)
                    .map(|s| s.to_string())
                    .unwrap_or_else(|| e.to_string()),
            }
        } else {
            VlmCommonError::Other {
                url,
                message: e.to_string(),
            }
        }
    }

    /// Reads `resp`'s body chunk by chunk, refusing it (without reading the
    /// rest) as soon as it is known to exceed the cap: from its
    /// `Content-Length`, or once the bytes read pass the cap.
    async fn read_capped(&self, mut resp: reqwest::Response) -> Result<Vec<u8>, VlmCommonError> {
        let limit = self.max_response_bytes;
        let too_large = || VlmCommonError::TooLarge {
            url: self.url.clone(),
            limit,
        };
        if resp.content_length().is_some_and(|n| n > limit as u64) {
            return Err(too_large());
        }
        let mut body = Vec::new();
        while let Some(chunk) = resp.chunk().await.map_err(|e| self.transport_error(e))? {
            if body.len() + chunk.len() > limit {
                return Err(too_large());
            }
            body.extend_from_slice(&chunk);
        }
        Ok(body)
    }

    async fn post_once(&self, body: &Value) -> Result<Value, VlmCommonError> {
        let mut req = self.client.post(&self.url).json(body);
        if let Some(k) = &self.bearer {
            req = req.bearer_auth(k);
        }
        let resp = req.send().await.map_err(|e| self.transport_error(e))?;
        let status = resp.status();
        let read = self.read_capped(resp).await;
        if !status.is_success() {
            let body = match read {
                Ok(bytes) => excerpt(&String::from_utf8_lossy(&bytes)),
                Err(VlmCommonError::TooLarge { limit, .. }) => {
                    format!("(a body of more than {limit} bytes, not read)")
                }
                Err(e) => return Err(e),
            };
            return Err(VlmCommonError::Status {
                url: self.url.clone(),
                status: status.as_u16(),
                body,
            });
        }
        let bytes = read?;
        serde_json::from_slice(&bytes).map_err(|e| VlmCommonError::NotJson {
            url: self.url.clone(),
            message: e.to_string(),
            body: excerpt(&String::from_utf8_lossy(&bytes)),
        })
    }
}

/// Reads an API key from the environment variable `var`; the error says which to set.
pub fn api_key_from_env(var: &str) -> Result<String, String> {
    match std::env::var(var) {
        Ok(k) if !k.trim().is_empty() => Ok(k.trim().to_string()),
        Ok(_) => Err(format!(
            "environment variable {var} (api_key_env) is empty; export the API key there or remove api_key_env"
        )),
        Err(_) => Err(format!(
            "environment variable {var} (api_key_env) is not set; export the API key there or remove api_key_env"
        )),
    }
}
