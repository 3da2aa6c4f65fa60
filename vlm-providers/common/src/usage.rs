//! Usage accounting of a provider's calls; every sum saturates at `u64::MAX`
//! instead of wrapping (a server may report absurd token counts).
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};
use vadf_api::TokenUsage;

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

fn add(counter: &AtomicU64, n: u64) {
    // The closure always returns Some, so the update cannot fail.
    let _ = counter.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |v| {
        Some(v.saturating_add(n))
    });
}

impl UsageCounter {
    /// Records a successful call.
    pub fn success(&self, usage: Option<TokenUsage>) {
        add(&self.requests, 1);
        if let Some(u) = usage {
            add(&self.prompt_tokens, u.prompt_tokens);
            add(&self.completion_tokens, u.completion_tokens);
        }
    }

    /// Records a call that failed for good.
    pub fn failure(&self) {
        add(&self.failures, 1);
    }

    /// Records one retry.
    pub fn retry(&self) {
        add(&self.retries, 1);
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

/// Adds `u` to `total`, each field saturating.
pub fn add_usage(total: &mut TokenUsage, u: TokenUsage) {
    total.prompt_tokens = total.prompt_tokens.saturating_add(u.prompt_tokens);
    total.completion_tokens = total.completion_tokens.saturating_add(u.completion_tokens);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn usage(p: u64, c: u64) -> TokenUsage {
        TokenUsage {
            prompt_tokens: p,
            completion_tokens: c,
        }
    }

    #[test]
    fn counter_sums_and_counts() {
        let c = UsageCounter::default();
        c.success(Some(usage(10, 2)));
        c.success(None);
        c.success(Some(usage(5, 1)));
        c.retry();
        c.failure();
        let t = c.totals();
        assert_eq!(
            (
                t.requests,
                t.failures,
                t.retries,
                t.prompt_tokens,
                t.completion_tokens
            ),
            (3, 1, 1, 15, 3)
        );
    }

    #[test]
    fn token_sums_saturate_instead_of_wrapping() {
        let c = UsageCounter::default();
        c.success(Some(usage(u64::MAX - 1, 3)));
        c.success(Some(usage(5, u64::MAX)));
        let t = c.totals();
        assert_eq!((t.prompt_tokens, t.completion_tokens), (u64::MAX, u64::MAX));
        let mut total = usage(u64::MAX, 1);
        add_usage(&mut total, usage(1, 2));
        assert_eq!(total, usage(u64::MAX, 3));
    }
}
