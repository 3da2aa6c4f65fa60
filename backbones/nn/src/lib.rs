//! # vadf-nn
//!
//! The layers Diffusion Policy's 1-D U-Net is made of, on `tch`, shared by
//! the `dp-unet` (DP-C) and `dp3` backbones: [`SinusoidalPosEmb`],
//! [`Conv1dBlock`], [`ConditionalResidualBlock1D`] (FiLM), [`Downsample1d`],
//! [`Upsample1d`] and the whole [`ConditionalUnet1D`], plus
//! [`load_dp_state_dict`], which loads weights saved under DP's PyTorch
//! parameter names.
//!
//! Parameter names equal DP's `state_dict` keys: tch joins `Path` segments
//! with `.` (a segment may not itself contain `.`), so
//! `vs.root() / "down_modules" / 0 / 0 / "blocks" / 0 / "block" / 0` holds
//! `down_modules.0.0.blocks.0.block.0.weight`, as in PyTorch.
#![warn(missing_docs)]

mod error;
mod layers;
mod load;
mod unet;

pub use error::NnError;
pub use layers::{
    conv1d, conv_transpose1d, linear, ConditionalResidualBlock1D, Conv1dBlock, Downsample1d,
    SinusoidalPosEmb, Upsample1d,
};
pub use load::{
    count_parameters, lerobot_to_dp_name, load_dp_state_dict, strip_prefix, LoadReport,
};
pub use unet::{ConditionalUnet1D, UnetConfig};
