//! # vadf-vlm-common
//!
//! What every VLM provider shares (`vadf-openai`, `vadf-ollama`,
//! `vadf-qwen-local`) and what the HVTS `vlm` oracle needs of it:
//!
//! - [`preprocess`]: the paper's image preprocessing (448×448 centre pad,
//!   Qwen2-VL's pixel bounds) and PNG/base64 encoding;
//! - [`subset`]: uniform frame subsets and image thinning (`max_images`);
//! - [`http`]: a JSON endpoint with a timeout, retries ([`retry`]: bounded,
//!   exponential back-off) and a response-size cap;
//! - [`usage`]: saturating usage accounting;
//! - [`excerpt`]: UTF-8-safe cuts of bodies for error messages;
//! - [`config`]: the config keys the providers share, with their defaults
//!   and checks.
//!
//! Its errors are [`VlmCommonError`]; providers wrap them in their own.
#![warn(missing_docs)]

pub mod config;
mod error;
pub mod excerpt;
pub mod http;
pub mod preprocess;
pub mod retry;
pub mod subset;
pub mod usage;

pub use config::{check_images, HttpKeys};
pub use error::VlmCommonError;
pub use excerpt::excerpt;
pub use http::{api_key_from_env, JsonEndpoint};
pub use preprocess::ImageOptions;
pub use retry::{with_retries, RetryPolicy};
pub use subset::{thin_images, uniform_subset};
pub use usage::{add_usage, UsageCounter, UsageTotals};
