//! Links the built-in plugin crates into the binary so their `inventory`
//! registrations are seen by `Registry::with_builtins`.
use vadf_hvts as _;
use vadf_ollama as _;
use vadf_openai as _;
