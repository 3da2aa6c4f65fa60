//! Links every built-in plugin crate into the binary so that their
//! `inventory` registrations are seen by `Registry::with_builtins`.
use vadf_aln as _;
