//! # vadf-nn
//!
//! The layers Diffusion Policy's 1-D U-Net is made of, on `tch`, shared by
//! the `dp-unet` (DP-C) and `dp3` backbones: [`SinusoidalPosEmb`],
//! [`Conv1dBlock`], [`ConditionalResidualBlock1D`] (FiLM), [`Downsample1d`],
//! [`Upsample1d`] and the whole [`ConditionalUnet1D`]; the one strict weight
//! loader of the workspace ([`load_strict`], [`load_tensors`], reporting in a
//! [`LoadReport`]), with which weights saved under DP's PyTorch parameter
//! names load; and [`optim::Adam`], AdamW with checkpointable moments.
//!
//! Parameter names equal DP's `state_dict` keys: tch joins `Path` segments
//! with `.` (a segment may not itself contain `.`), so
//! `vs.root() / "down_modules" / 0 / 0 / "blocks" / 0 / "block" / 0` holds
//! `down_modules.0.0.blocks.0.block.0.weight`, as in PyTorch.
#![warn(missing_docs)]

mod error;
mod layers;
mod load;
pub mod optim;
mod unet;

pub use error::NnError;
pub use layers::{
    conv1d, conv2d, conv_transpose1d, linear, ConditionalResidualBlock1D, Conv1dBlock,
    Downsample1d, Film, SinusoidalPosEmb, Upsample1d,
};
pub use load::{count_parameters, load_strict, load_tensors, strip_prefix, LoadReport};
pub use unet::{ConditionalUnet1D, UnetConfig, UnetPlan};
