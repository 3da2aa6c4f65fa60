//! The benchmarks behind `vadf bench`: each compares against its baseline
//! measured side by side in the same run and reports ratios.
pub mod aln;
pub mod denoiser;
pub mod hvts;
pub mod hvts_vlm;
pub mod pipeline;
pub mod stats;
pub mod sweep;
pub mod train;
