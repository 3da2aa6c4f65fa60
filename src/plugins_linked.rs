//! Links the built-in plugin crates into the binary so their `inventory`
//! registrations are seen by `Registry::with_builtins`.
use vadf_arx5 as _;
