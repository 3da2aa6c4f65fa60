//! The crate's error: a VLM exchange that failed (transport, status, body)
//! or an image that cannot be prepared.
use vadf_api::VadfError;

/// Errors of the shared VLM plumbing.
#[derive(Debug, thiserror::Error)]
pub enum VlmCommonError {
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
        /// The response body (an excerpt).
        body: String,
    },
    /// The body was not JSON.
    #[error("{url} answered with a body that is not JSON ({message}): {body}")]
    NotJson {
        /// The URL.
        url: String,
        /// The parse error.
        message: String,
        /// The body (an excerpt).
        body: String,
    },
    /// The body is larger than the response-size cap.
    #[error("{url} sent a reply of more than {limit} bytes (the response-size cap of a VLM reply); check that base_url points at the VLM server and that the request asks for a bounded reply (max_tokens)")]
    TooLarge {
        /// The URL.
        url: String,
        /// The cap in bytes.
        limit: usize,
    },
    /// Any other transport failure.
    #[error("request to {url} failed: {message}")]
    Other {
        /// The URL.
        url: String,
        /// The client's message.
        message: String,
    },
    /// An image could not be prepared.
    #[error("image preprocessing: {0}")]
    Image(String),
}

impl VlmCommonError {
    /// Whether trying again may help (connect errors, timeouts, 429, 5xx).
    pub fn retryable(&self) -> bool {
        match self {
            VlmCommonError::Connect { .. } | VlmCommonError::Timeout { .. } => true,
            VlmCommonError::Status { status, .. } => *status == 429 || *status >= 500,
            VlmCommonError::NotJson { .. }
            | VlmCommonError::TooLarge { .. }
            | VlmCommonError::Other { .. }
            | VlmCommonError::Image(_) => false,
        }
    }
}

impl From<VlmCommonError> for VadfError {
    fn from(e: VlmCommonError) -> Self {
        VadfError::plugin("vadf-vlm-common", e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_classes() {
        let s = |status| VlmCommonError::Status {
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
        let big = VlmCommonError::TooLarge {
            url: "u".into(),
            limit: 8,
        };
        assert!(!big.retryable());
        assert!(!VlmCommonError::Image("x".into()).retryable());
    }
}
