//! # vadf-vision
//!
//! Image observation encoders of the reference image policies, on `tch`,
//! selected by a backbone's `image_encoder` table ([`ImageEncoderConfig`]):
//! Diffusion Policy's ResNet-18 with GroupNorm and global pooling (`dp`,
//! its image Push-T config) and LeRobot's `DiffusionRgbEncoder` with
//! spatial-softmax keypoints (`lerobot`, its `diffusion_pusht`). Parameter
//! names are the references' `state_dict` names, so their checkpoints load.
//! The building blocks: [`resnet::ResNet18`] (torchvision layout) and
//! [`crop::Crop`] (the references' train and eval crops).
#![warn(missing_docs)]

pub mod crop;
mod encoder;
mod error;
pub mod resnet;
#[cfg(feature = "testing")]
pub mod testing;

pub use encoder::{
    keypoint_grid, EncoderKind, ImageEncoder, ImageEncoderConfig, IMAGENET_MEAN, IMAGENET_STD,
};
pub use error::VisionError;
