//! Cutting text for error messages and logs without splitting a character:
//! the contract's helpers ([`vadf_api::text`]), which process plugins use too.
pub use vadf_api::text::{excerpt, prefix, EXCERPT_BYTES};
