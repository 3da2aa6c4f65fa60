//! # vadf-dp3
//!
//! DP3 (3D Diffusion Policy, Ze et al.): a light PointNet encoder over
//! cropped, farthest-point-sampled point clouds plus a state MLP (128 features
//! per observation step), whose features over the observation window condition
//! a ConditionalUnet1D (global condition).
//!
//! * [`prepare_cloud`] crops a raw cloud to the workspace box and FPS-samples it
//!   to the configured count; the runtime applies it to `RobotIo` observations.
//! * [`Dp3Encoder`] is DP3's `DP3Encoder` (`PointNetEncoderXYZ` with LayerNorms).
//! * [`Dp3`] is the `dp3` denoiser plugin: encoder features of each obs step,
//!   flattened, as the global condition of vadf-nn's [`ConditionalUnet1D`].
#![warn(missing_docs)]

pub mod cloud;
mod denoiser;
pub mod encoder;

use rand_distr::{Distribution, Uniform};
use tch::{nn::VarStore, Device, Kind, Tensor};
use vadf_api::VadfError;

pub use cloud::{crop_cloud, farthest_point_sample, prepare_cloud, Crop};
pub use denoiser::{Dp3, Dp3Config, Dp3Params, PLUGIN_NAME};
pub use encoder::{Dp3Encoder, EncoderConfig, PointNetEncoderXyz};
pub use vadf_nn::{ConditionalUnet1D, LoadReport, UnetConfig};

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum Dp3Error {
    /// A configuration value is not usable.
    #[error("`{key}`: {message}")]
    Config {
        /// The parameter.
        key: String,
        /// What is wrong and what is valid.
        message: String,
    },
    /// No point of a cloud is left after the crop.
    #[error(
        "point cloud empty after the workspace crop ({raw} raw points, crop {crop:?}); \
         check the camera and that `crop` is in the cloud's frame"
    )]
    EmptyCloud {
        /// Points before the crop.
        raw: usize,
        /// The crop box.
        crop: Option<Crop>,
    },
    /// An input tensor has the wrong shape.
    #[error("{tensor}: expected {expected}, found {found}")]
    Shape {
        /// Which tensor.
        tensor: String,
        /// Expected shape.
        expected: String,
        /// Found shape.
        found: String,
    },
    /// Imported weights do not fit the model (the report names each tensor
    /// missing, unexpected, mis-shaped or of another dtype).
    #[error(
        "DP3: {0}; names are DP3 policy state_dict keys (`obs_encoder.*`, `model.*`), other \
         shapes mean another configuration: check state_dim, action_dim, n_obs_steps, \
         down_dims and encoder sizes"
    )]
    Weights(#[source] vadf_nn::NnError),
    /// libtorch failed.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Whether a DP3 policy `state_dict` key is one of this model's weights
/// (`obs_encoder.*`, `model.*`); the rest (`normalizer.*`...) is not.
pub fn is_weight_name(name: &str) -> bool {
    name.starts_with("obs_encoder.") || name.starts_with("model.")
}

/// Copies every variable of `vs` from `tensors` by name with vadf-nn's
/// strict loader; keys that are no weight ([`is_weight_name`]) are only
/// listed in [`LoadReport::unused`]. Errors, before changing anything,
/// naming each missing, unexpected, mis-shaped (both shapes) or wrongly
/// typed tensor.
pub fn load_named(
    vs: &VarStore,
    tensors: &std::collections::HashMap<String, Tensor>,
) -> Result<LoadReport, Dp3Error> {
    let source: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    vadf_nn::load_strict(vs, &source, |n| !is_weight_name(n)).map_err(Dp3Error::Weights)
}

impl From<Dp3Error> for VadfError {
    fn from(e: Dp3Error) -> Self {
        VadfError::plugin("vadf-dp3", e)
    }
}

/// PyTorch's default initialisation of `nn.Linear`, `nn.Conv1d` and
/// `nn.ConvTranspose1d` (`kaiming_uniform_(a=√5)`, i.e. U(±1/√fan_in) for
/// weights and biases, `fan_in = size(1) * kernel`) for every `weight` of two
/// or more dimensions under `prefix` and its sibling `bias`, drawn from a
/// seeded ChaCha8 stream in name order. Norm layers keep ones / zeros.
pub fn init_torch_default(vs: &VarStore, prefix: &str, seed: u64) {
    let mut rng = vadf_api::rng::seeded(seed);
    let vars = vs.variables();
    let mut names: Vec<&String> = vars
        .keys()
        .filter(|n| n.starts_with(prefix) && n.ends_with(".weight") && vars[*n].dim() >= 2)
        .collect();
    names.sort();
    tch::no_grad(|| {
        for w in names {
            let fan_in: i64 = vars[w].size()[1..].iter().product();
            let bound = 1.0 / (fan_in as f32).sqrt();
            let u = Uniform::new_inclusive(-bound, bound).expect("valid bound");
            let bias = format!("{}.bias", w.trim_end_matches(".weight"));
            for name in [w.as_str(), bias.as_str()] {
                if let Some(v) = vars.get(name) {
                    let vals: Vec<f32> = (0..v.numel()).map(|_| u.sample(&mut rng)).collect();
                    let t = Tensor::from_slice(&vals)
                        .view(v.size().as_slice())
                        .to_device(v.device());
                    let mut v = v.shallow_clone();
                    v.copy_(&t);
                }
            }
        }
    });
}

/// Brings a batch of clouds `[B, To, N, 3]` to `[B, To, n_points, 3]`: left
/// as is when `N == n_points`, otherwise every cloud goes through
/// [`prepare_cloud`] (crop, FPS, repeat-padding) on the CPU.
pub fn prepare_batch(
    points: &Tensor,
    crop: Option<&Crop>,
    n_points: usize,
) -> Result<Tensor, Dp3Error> {
    let s = points.size();
    if s.len() != 4 || s[3] != 3 {
        return Err(Dp3Error::Shape {
            tensor: "obs.points".into(),
            expected: "[B, n_obs_steps, N, 3]".into(),
            found: format!("{s:?}"),
        });
    }
    if s[2] == n_points as i64 {
        return Ok(points.shallow_clone());
    }
    let (b, to, n) = (s[0], s[1], s[2] as usize);
    let flat: Vec<f32> = Vec::<f32>::try_from(
        points
            .to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .contiguous()
            .view([-1]),
    )?;
    let mut out = Vec::with_capacity((b * to) as usize * n_points * 3);
    for cloud in flat.chunks_exact(n * 3).take((b * to) as usize) {
        let pts: Vec<[f32; 3]> = cloud.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        for p in prepare_cloud(&pts, crop, n_points)? {
            out.extend_from_slice(&p);
        }
    }
    if b * to == 0 {
        return Ok(Tensor::zeros(
            [b, to, n_points as i64, 3],
            (Kind::Float, points.device()),
        ));
    }
    Ok(Tensor::from_slice(&out)
        .view([b, to, n_points as i64, 3])
        .to_device(points.device()))
}
