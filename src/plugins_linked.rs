//! Links the built-in plugin crates so their `inventory` registrations are
//! part of the binary.
use vadf_sim as _;
