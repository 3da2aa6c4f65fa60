//! The config keys the providers share: their defaults and their checks.
//!
//! Each provider keeps the keys flat in its own `#[serde(deny_unknown_fields)]`
//! struct (with its own defaults for `base_url` and `timeout_s`) and hands
//! them here as [`HttpKeys`]; a `#[serde(flatten)]` common struct would drop
//! the key's name from type errors and the valid keys from unknown-key errors.
use vadf_api::{BuildContext, Result};

use crate::{ImageOptions, JsonEndpoint, RetryPolicy, VlmCommonError};

/// Default `max_retries`.
pub fn default_max_retries() -> u32 {
    3
}

/// Default `backoff_ms`.
pub fn default_backoff_ms() -> u64 {
    500
}

/// Default `max_backoff_ms`.
pub fn default_max_backoff_ms() -> u64 {
    8000
}

/// The most `max_images` an HTTP provider accepts.
pub const HTTP_MAX_IMAGES: usize = 1024;

/// The keys every HTTP provider's table has.
#[derive(Debug, Clone, Copy)]
pub struct HttpKeys<'a> {
    /// `base_url`: the server root the provider's path is appended to.
    pub base_url: &'a str,
    /// `model`: the model the server serves.
    pub model: &'a str,
    /// `timeout_s`: the per-request timeout.
    pub timeout_s: f64,
    /// `max_retries`, `backoff_ms`, `max_backoff_ms`.
    pub retry: RetryPolicy,
    /// `max_images`: most images per request.
    pub max_images: Option<usize>,
    /// `image`: the preprocessing.
    pub image: &'a ImageOptions,
}

impl HttpKeys<'_> {
    /// Checks the keys; each message names its key. `model_hint` says what
    /// `model` must name (e.g. "the served model").
    pub fn check(&self, ctx: &BuildContext, model_hint: &str) -> Result<()> {
        let base_url = self.base_url;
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
        let t = self.timeout_s;
        if !(t.is_finite() && t > 0.0 && t <= 3600.0) {
            return Err(ctx.config_error(
                "timeout_s",
                format!("{t} is out of range; valid: > 0 ..= 3600"),
            ));
        }
        ctx.check_range("max_retries", self.retry.max_retries, 0, 20)?;
        check_images(ctx, self.max_images, HTTP_MAX_IMAGES, self.image)?;
        if self.model.trim().is_empty() {
            return Err(ctx.config_error("model", format!("must name {model_hint}")));
        }
        Ok(())
    }

    /// Refuses an API key (the key `key`, e.g. `api_key_env`) over plain
    /// `http://` to a host that is not loopback (see [`key_transport`]).
    pub fn check_key_transport(&self, ctx: &BuildContext, key: &str) -> Result<()> {
        key_transport(self.base_url).map_err(|m| ctx.config_error(key, m))
    }

    /// The endpoint at `base_url` (trailing `/` dropped) followed by `path`.
    pub fn endpoint(
        &self,
        path: &str,
        bearer: Option<String>,
    ) -> std::result::Result<JsonEndpoint, VlmCommonError> {
        let url = format!("{}{path}", self.base_url.trim_end_matches('/'));
        JsonEndpoint::new(url, bearer, self.timeout_s, self.retry)
    }
}

/// `Err` with what to do when an API key would go to `base_url` over plain
/// `http://` to a host other than this machine: anyone on the way could
/// read it. Call it when a key is configured.
pub fn key_transport(base_url: &str) -> std::result::Result<(), String> {
    let url =
        reqwest::Url::parse(base_url).map_err(|e| format!("`{base_url}` is not a URL: {e}"))?;
    if url.scheme() == "http" && !is_loopback(&url) {
        return Err(format!(
            "an API key is set but `base_url` `{base_url}` is plain http to a host that is not loopback, so the key would cross the network readable; use https, or a loopback address (127.0.0.1, ::1, localhost) for a local server"
        ));
    }
    Ok(())
}

/// Whether the URL's host is this machine: `localhost` or a loopback IP.
fn is_loopback(url: &reqwest::Url) -> bool {
    let Some(host) = url.host_str() else {
        return false;
    };
    // The URL parser normalised IPs (`127.1` is `127.0.0.1`, IPv6 in brackets).
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// Checks `max_images` (1 ..= `max`) and `image`; messages name the key.
pub fn check_images(
    ctx: &BuildContext,
    max_images: Option<usize>,
    max: usize,
    image: &ImageOptions,
) -> Result<()> {
    if let Some(m) = max_images {
        ctx.check_range("max_images", m, 1, max)?;
    }
    image.check().map_err(|m| ctx.config_error("image", m))
}
