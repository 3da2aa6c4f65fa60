//! Links every built-in plugin crate into the binary so their `inventory`
//! registrations are seen by `Registry::with_builtins`.
use vadf_dp_unet as _;
use vadf_noise as _;
