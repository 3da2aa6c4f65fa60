//! Built-in plugin crates linked into the `vadf` binary so that their
//! `inventory` registrations are present at run time.
use vadf_data as _;
use vadf_gym as _;
