//! The HTTP part every VLM provider shares: a client with a timeout, a POST
//! with bounded retries and exponential back-off (connect errors, timeouts,
//! 429 and 5xx are retried; other 4xx are not), and usage accounting.
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// A failed HTTP exchange.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// The server could not be reached (refused, DNS, TLS...).
    #[error("cannot connect to {url}: {message}; is the server running and the base_url right?")]
    Connect {
        /// The URL.
        url: String,
        /// The client's message.
        message: String,
    },
    /// No answer within the timeout.
    #[error("no reply from {url} within {timeout_s} s (timeout_s)")]
    Timeout {
        /// The URL.
        url: String,
        /// The configured timeout.
        timeout_s: f64,
    },
    /// The server answered with an error status.
    #[error("{url} answered HTTP {status}: {body}")]
    Status {
        /// The URL.
        url: String,
        /// The status code.
        status: u16,
        /// The response body (truncated).
        body: String,
    },
    /// The body was not JSON.
    #[error("{url} answered with a body that is not JSON ({message}): {body}")]
    NotJson {
        /// The URL.
        url: String,
        /// The parse error.
        message: String,
        /// The body (truncated).
        body: String,
    },
    /// Any other transport failure.
    #[error("request to {url} failed: {message}")]
    Other {
        /// The URL.
        url: String,
        /// The client's message.
        message: String,
    },
}

impl HttpError {
    /// Whether trying again may help (connect errors, timeouts, 429, 5xx).
    pub fn retryable(&self) -> bool {
        match self {
            HttpError::Connect { .. } | HttpError::Timeout { .. } => true,
            HttpError::Status { status, .. } => *status == 429 || *status >= 500,
            HttpError::NotJson { .. } | HttpError::Other { .. } => false,
        }
    }
}

/// Bounded retries with exponential back-off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    /// Retries after the first attempt.
    pub max_retries: u32,
    /// Wait before the first retry; doubles each time.
    pub backoff_ms: u64,
    /// Upper bound of one wait.
    pub max_backoff_ms: u64,
}

impl RetryPolicy {
    /// The wait before retry number `attempt` (0-based).
    pub fn delay(&self, attempt: u32) -> Duration {
        let ms = self
            .backoff_ms
            .saturating_mul(1u64 << attempt.min(20))
            .min(self.max_backoff_ms);
        Duration::from_millis(ms)
    }
}

/// Totals of a provider's calls, readable at any time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct UsageTotals {
    /// Chat calls that returned a reply.
    pub requests: u64,
    /// Chat calls that failed after all retries.
    pub failures: u64,
    /// Retries made.
    pub retries: u64,
    /// Prompt tokens summed over replies that reported usage.
    pub prompt_tokens: u64,
    /// Generated tokens summed likewise.
    pub completion_tokens: u64,
}

impl std::fmt::Display for UsageTotals {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} requests ({} failed, {} retries), {} prompt + {} completion tokens",
            self.requests, self.failures, self.retries, self.prompt_tokens, self.completion_tokens
        )
    }
}

/// Thread-safe usage counters.
#[derive(Debug, Default)]
pub struct UsageCounter {
    requests: AtomicU64,
    failures: AtomicU64,
    retries: AtomicU64,
    prompt_tokens: AtomicU64,
    completion_tokens: AtomicU64,
}

impl UsageCounter {
    /// Records a successful call.
    pub fn success(&self, usage: Option<vadf_api::TokenUsage>) {
        self.requests.fetch_add(1, Ordering::Relaxed);
        if let Some(u) = usage {
            self.prompt_tokens
                .fetch_add(u.prompt_tokens, Ordering::Relaxed);
            self.completion_tokens
                .fetch_add(u.completion_tokens, Ordering::Relaxed);
        }
    }

    /// Records a call that failed for good.
    pub fn failure(&self) {
        self.failures.fetch_add(1, Ordering::Relaxed);
    }

    /// Records one retry.
    pub fn retry(&self) {
        self.retries.fetch_add(1, Ordering::Relaxed);
    }

    /// The totals now.
    pub fn totals(&self) -> UsageTotals {
        UsageTotals {
            requests: self.requests.load(Ordering::Relaxed),
            failures: self.failures.load(Ordering::Relaxed),
            retries: self.retries.load(Ordering::Relaxed),
            prompt_tokens: self.prompt_tokens.load(Ordering::Relaxed),
            completion_tokens: self.completion_tokens.load(Ordering::Relaxed),
        }
    }
}

/// Builds the shared client: request timeout, no idle connection pool (the
/// client is used from several runtimes; a pooled connection from a runtime
/// that has ended would fail the next call).
pub fn client(timeout_s: f64) -> Result<reqwest::Client, HttpError> {
    reqwest::Client::builder()
        .timeout(Duration::from_secs_f64(timeout_s))
        .pool_max_idle_per_host(0)
        .build()
        .map_err(|e| HttpError::Other {
            url: String::new(),
            message: e.to_string(),
        })
}

fn truncate(s: &str) -> String {
    const MAX: usize = 500;
    if s.len() <= MAX {
        s.to_string()
    } else {
        let mut end = MAX;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        format!("{}… ({} bytes)", &s[..end], s.len())
    }
}

async fn post_once(
    client: &reqwest::Client,
    url: &str,
    bearer: Option<&str>,
    body: &Value,
    timeout_s: f64,
) -> Result<Value, HttpError> {
    let mut req = client.post(url).json(body);
    if let Some(k) = bearer {
        req = req.bearer_auth(k);
    }
    let map = |e: reqwest::Error| {
        if e.is_timeout() {
            HttpError::Timeout {
                url: url.to_string(),
                timeout_s,
            }
        } else if e.is_connect() {
            HttpError::Connect {
                url: url.to_string(),
                message: std::error::Error::source(&e)
                    .map(|s| s.to_string())
                    .unwrap_or_else(|| e.to_string()),
            }
        } else {
            HttpError::Other {
                url: url.to_string(),
                message: e.to_string(),
            }
        }
    };
    let resp = req.send().await.map_err(map)?;
    let status = resp.status();
    let text = resp.text().await.map_err(map)?;
    if !status.is_success() {
        return Err(HttpError::Status {
            url: url.to_string(),
            status: status.as_u16(),
            body: truncate(&text),
        });
    }
    serde_json::from_str(&text).map_err(|e| HttpError::NotJson {
        url: url.to_string(),
        message: e.to_string(),
        body: truncate(&text),
    })
}

/// POSTs `body` as JSON and parses the JSON reply, retrying per `policy`.
/// Every retry is logged at `warn` with the reason and the wait.
pub async fn post_json(
    client: &reqwest::Client,
    url: &str,
    bearer: Option<&str>,
    body: &Value,
    policy: RetryPolicy,
    timeout_s: f64,
    usage: &UsageCounter,
) -> Result<Value, HttpError> {
    let mut attempt = 0u32;
    loop {
        match post_once(client, url, bearer, body, timeout_s).await {
            Ok(v) => return Ok(v),
            Err(e) if e.retryable() && attempt < policy.max_retries => {
                let wait = policy.delay(attempt);
                tracing::warn!(
                    target: "vadf::vlm",
                    "attempt {}/{} failed: {e}; retrying in {} ms",
                    attempt + 1,
                    policy.max_retries + 1,
                    wait.as_millis()
                );
                usage.retry();
                tokio::time::sleep(wait).await;
                attempt += 1;
            }
            Err(e) => {
                usage.failure();
                if e.retryable() {
                    tracing::warn!(target: "vadf::vlm", "giving up after {} attempts: {e}", attempt + 1);
                } else {
                    tracing::warn!(target: "vadf::vlm", "not retried: {e}");
                }
                return Err(e);
            }
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_and_caps() {
        let p = RetryPolicy {
            max_retries: 5,
            backoff_ms: 100,
            max_backoff_ms: 350,
        };
        let d: Vec<u128> = (0..4).map(|a| p.delay(a).as_millis()).collect();
        assert_eq!(d, vec![100, 200, 350, 350]);
    }

    #[test]
    fn retry_classes() {
        let s = |status| HttpError::Status {
            url: "u".into(),
            status,
            body: String::new(),
        };
        assert!(s(500).retryable());
        assert!(s(503).retryable());
        assert!(s(429).retryable());
        assert!(!s(400).retryable());
        assert!(!s(401).retryable());
        assert!(!s(404).retryable());
    }
}
