//! Test support for plugin crates (cargo feature `testing`): [`fixtures`] for
//! the values tests build again and again, and [`conformance`], one suite per
//! trait that every implementation, built-in or third-party, is run against.
pub mod conformance;
pub mod fixtures;
