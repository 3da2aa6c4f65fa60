//! Links every built-in plugin crate into the application so their
//! `inventory` registrations reach the runtime's registry (the runtime itself
//! names no concrete plugin).
use vadf_aln as _;
use vadf_arx5 as _;
use vadf_data as _;
use vadf_dp3 as _;
use vadf_dp_transformer as _;
use vadf_dp_unet as _;
use vadf_gym as _;
use vadf_hvts as _;
use vadf_noise as _;
use vadf_ollama as _;
use vadf_openai as _;
#[cfg(feature = "qwen-local")]
use vadf_qwen_local as _;
use vadf_sim as _;
use vadf_torchscript as _;
