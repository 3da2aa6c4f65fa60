//! Conformance suites: one per plugin trait, each checking the contract the
//! trait's documentation states (shapes, determinism, state round trips,
//! errors rather than panics on bad input). Every suite has a `check`
//! returning [`ConformanceFailure`] with everything that failed, and an
//! `assert_conforms` that panics with that list, for `#[test]`s.
//!
//! ```ignore
//! #[test]
//! fn ddim_conforms() {
//!     let reg = Registry::with_builtins().unwrap();
//!     let ctx = fixtures::context(&reg, fixtures::dims(2, 2, 16));
//!     let table = "kind = \"ddim\"".parse().unwrap();
//!     let s = reg.build_noise_scheduler(&ctx, &table).unwrap();
//!     conformance::noise_scheduler::assert_conforms(s.as_ref());
//! }
//! ```
use std::fmt;
use std::future::Future;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::pin::Pin;
use std::task::{Context, Poll};

use crate::{Result, VadfError};

pub mod dataset;
pub mod denoiser;
pub mod episode_sampler;
pub mod noise_scheduler;
pub mod robot;
pub mod scheduler;
pub mod stage_oracle;
pub mod timestep_sampler;

/// What a suite found wrong: one line per failed check.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConformanceFailure {
    /// The suite, e.g. `denoiser`.
    pub suite: &'static str,
    /// Each failed check, saying what was expected and what happened.
    pub failures: Vec<String>,
}

impl ConformanceFailure {
    /// Whether some failure message contains `text`.
    pub fn mentions(&self, text: &str) -> bool {
        self.failures.iter().any(|f| f.contains(text))
    }
}

impl fmt::Display for ConformanceFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} conformance: {} check(s) failed:",
            self.suite,
            self.failures.len()
        )?;
        for x in &self.failures {
            writeln!(f, "  - {x}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConformanceFailure {}

/// Panics with the failure list (the `assert_conforms` of every suite).
pub(crate) fn or_panic(r: std::result::Result<(), ConformanceFailure>) {
    if let Err(f) = r {
        panic!("{f}");
    }
}

/// Collects the failures of one suite run. Plugin code runs under
/// `catch_unwind`, so a panicking plugin is a reported failure, not a
/// crashed suite.
pub(crate) struct Report {
    suite: &'static str,
    failures: Vec<String>,
}

impl Report {
    pub(crate) fn new(suite: &'static str) -> Self {
        Report {
            suite,
            failures: Vec::new(),
        }
    }

    pub(crate) fn fail(&mut self, message: impl Into<String>) {
        self.failures.push(message.into());
    }

    /// Records `message()` unless `ok`; returns `ok`.
    pub(crate) fn expect(&mut self, ok: bool, message: impl FnOnce() -> String) -> bool {
        if !ok {
            self.fail(message());
        }
        ok
    }

    /// Runs `f`; an error or a panic is a failure of `what`.
    pub(crate) fn call<T>(&mut self, what: &str, f: impl FnOnce() -> Result<T>) -> Option<T> {
        let r = catch_unwind(AssertUnwindSafe(f));
        self.settle(what, r)
    }

    /// Runs `f`, which may refuse its input: an error is `None`, a panic a failure.
    pub(crate) fn optional<T>(&mut self, what: &str, f: impl FnOnce() -> Result<T>) -> Option<T> {
        match catch_unwind(AssertUnwindSafe(f)) {
            Ok(r) => r.ok(),
            Err(p) => {
                self.fail(format!(
                    "{what} panicked: {}",
                    crate::error::panic_message(&*p)
                ));
                None
            }
        }
    }

    /// Runs `f`, which is given bad input: it must return an error, and not
    /// one made of a caught panic.
    pub(crate) fn rejects<T>(&mut self, what: &str, f: impl FnOnce() -> Result<T>) {
        let r = catch_unwind(AssertUnwindSafe(f));
        self.settle_rejection(what, r)
    }

    /// [`Report::call`] for a future.
    pub(crate) async fn call_async<T>(
        &mut self,
        what: &str,
        f: impl Future<Output = Result<T>>,
    ) -> Option<T> {
        let r = CatchUnwind(Box::pin(f)).await;
        self.settle(what, r)
    }

    /// [`Report::rejects`] for a future.
    pub(crate) async fn rejects_async<T>(
        &mut self,
        what: &str,
        f: impl Future<Output = Result<T>>,
    ) {
        let r = CatchUnwind(Box::pin(f)).await;
        self.settle_rejection(what, r)
    }

    fn settle<T>(&mut self, what: &str, r: std::thread::Result<Result<T>>) -> Option<T> {
        match r {
            Ok(Ok(v)) => Some(v),
            Ok(Err(e)) => {
                self.fail(format!("{what} failed: {e}"));
                None
            }
            Err(p) => {
                self.fail(format!(
                    "{what} panicked: {}",
                    crate::error::panic_message(&*p)
                ));
                None
            }
        }
    }

    fn settle_rejection<T>(&mut self, what: &str, r: std::thread::Result<Result<T>>) {
        match r {
            Ok(Ok(_)) => self.fail(format!("{what} was accepted; it must return an error")),
            Ok(Err(VadfError::Panicked { message, .. })) => self.fail(format!(
                "{what} panicked (caught by a guard: {message}); check the input and return an \
                 error naming what is wrong"
            )),
            Ok(Err(_)) => {}
            Err(p) => self.fail(format!(
                "{what} panicked ({}); it must return an error",
                crate::error::panic_message(&*p)
            )),
        }
    }

    pub(crate) fn finish(self) -> std::result::Result<(), ConformanceFailure> {
        if self.failures.is_empty() {
            Ok(())
        } else {
            Err(ConformanceFailure {
                suite: self.suite,
                failures: self.failures,
            })
        }
    }
}

/// A future whose panics become `Err` of its output, like `catch_unwind`.
struct CatchUnwind<'a, T>(Pin<Box<dyn Future<Output = T> + 'a>>);

impl<T> Future for CatchUnwind<'_, T> {
    type Output = std::thread::Result<T>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let fut = self.0.as_mut();
        match catch_unwind(AssertUnwindSafe(|| fut.poll(cx))) {
            Ok(Poll::Pending) => Poll::Pending,
            Ok(Poll::Ready(v)) => Poll::Ready(Ok(v)),
            Err(p) => Poll::Ready(Err(p)),
        }
    }
}

/// Whether `a` and `b` agree to within `tol` element-wise.
pub(crate) fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}
