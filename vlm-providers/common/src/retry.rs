//! Bounded retries with exponential back-off: errors that may pass
//! ([`VlmCommonError::retryable`]: connect errors, timeouts, 429, 5xx) are
//! tried again after a doubling wait; others are returned at once.
use std::future::Future;
use std::time::Duration;

use crate::{UsageCounter, VlmCommonError};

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

/// Runs `call` until it succeeds, fails with an error that is not
/// retryable, or `policy.max_retries` retries are spent. Every retry is
/// logged at `warn` (target `vadf::vlm`) with the reason and the wait and
/// counted in `usage`; a call that fails for good is counted as a failure.
pub async fn with_retries<T, F, Fut>(
    policy: RetryPolicy,
    usage: &UsageCounter,
    mut call: F,
) -> Result<T, VlmCommonError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, VlmCommonError>>,
{
    let mut attempt = 0u32;
    loop {
        match call().await {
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

#[cfg(test)]
mod tests {
    use std::cell::RefCell;
    use std::collections::VecDeque;

    use super::*;

    const FAST: RetryPolicy = RetryPolicy {
        max_retries: 2,
        backoff_ms: 1,
        max_backoff_ms: 2,
    };

    fn status(code: u16) -> VlmCommonError {
        VlmCommonError::Status {
            url: "u".into(),
            status: code,
            body: String::new(),
        }
    }

    /// Runs `with_retries` over scripted outcomes; returns the result and
    /// how many attempts were made.
    fn run(
        policy: RetryPolicy,
        script: Vec<Result<u32, VlmCommonError>>,
    ) -> (Result<u32, VlmCommonError>, usize, UsageCounter) {
        let script = RefCell::new(VecDeque::from(script));
        let calls = RefCell::new(0);
        let usage = UsageCounter::default();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap();
        let r = rt.block_on(with_retries(policy, &usage, || {
            *calls.borrow_mut() += 1;
            let next = script.borrow_mut().pop_front().expect("script exhausted");
            async move { next }
        }));
        let n = *calls.borrow();
        (r, n, usage)
    }

    #[test]
    fn backoff_doubles_and_caps() {
        let p = RetryPolicy {
            max_retries: 5,
            backoff_ms: 100,
            max_backoff_ms: 350,
        };
        let d: Vec<u128> = (0..4).map(|a| p.delay(a).as_millis()).collect();
        assert_eq!(d, vec![100, 200, 350, 350]);
        let huge = RetryPolicy {
            max_retries: 64,
            backoff_ms: u64::MAX / 2,
            max_backoff_ms: u64::MAX,
        };
        assert_eq!(huge.delay(63), Duration::from_millis(u64::MAX));
    }

    #[test]
    fn retryable_errors_are_retried_until_success() {
        let (r, n, usage) = run(FAST, vec![Err(status(500)), Err(status(429)), Ok(7)]);
        assert_eq!(r.unwrap(), 7);
        assert_eq!(n, 3);
        let t = usage.totals();
        assert_eq!((t.retries, t.failures), (2, 0));
    }

    #[test]
    fn retries_are_bounded() {
        let (r, n, usage) = run(
            FAST,
            vec![Err(status(503)), Err(status(503)), Err(status(503))],
        );
        assert!(r.unwrap_err().to_string().contains("HTTP 503"));
        assert_eq!(n, 3, "1 attempt + max_retries 2");
        let t = usage.totals();
        assert_eq!((t.retries, t.failures), (2, 1));
    }

    #[test]
    fn other_errors_are_not_retried() {
        let (r, n, usage) = run(FAST, vec![Err(status(400)), Ok(1)]);
        assert!(r.is_err());
        assert_eq!(n, 1);
        assert_eq!(usage.totals().retries, 0);
        let none = RetryPolicy {
            max_retries: 0,
            ..FAST
        };
        let (r, n, _) = run(none, vec![Err(status(500)), Ok(1)]);
        assert!(r.is_err());
        assert_eq!(n, 1);
    }
}
