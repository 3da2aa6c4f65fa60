//! The two image encoders, selected by [`ImageEncoderConfig::kind`]:
//!
//! - `dp`: Diffusion Policy's `MultiImageObsEncoder` for one RGB key
//!   (`diffusion_policy/model/vision/multi_image_obs_encoder.py`) after
//!   DP's image range normaliser (`[0, 1]` → `[-1, 1]`): crop
//!   (`CropRandomizer` at train, `CenterCrop` at eval), ImageNet
//!   normalisation, ResNet-18 with GroupNorm and `fc = Identity`, i.e. global
//!   average pooling to 512 features. Parameters under
//!   `obs_encoder.key_model_map.<camera>.` in torchvision's names.
//! - `lerobot`: LeRobot's `DiffusionRgbEncoder`
//!   (`lerobot/policies/diffusion/modeling_diffusion.py`): crop (`RandomCrop`
//!   at train, `CenterCrop` at eval), the ResNet-18 trunk with GroupNorm,
//!   `SpatialSoftmax` with `keypoints` 1×1-conv keypoints, `Linear(2K, 2K)`
//!   and ReLU. Parameters under `rgb_encoder.` (`backbone.{0,1,4..7}`,
//!   `pool.nets`, `out`); the fixed `pool.pos_grid` buffer is computed, not stored.
use serde::{Deserialize, Serialize};
use tch::nn;
use tch::{Kind, Tensor};

use crate::crop::{Crop, RandomCrop};
use crate::resnet::{Layout, ResNet18};
use crate::VisionError;

/// ImageNet's per-channel mean (torchvision's `Normalize` in DP).
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// ImageNet's per-channel standard deviation.
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// Which reference encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EncoderKind {
    /// Diffusion Policy's ResNet-18 (GroupNorm) with global average pooling.
    Dp,
    /// LeRobot's ResNet-18 trunk (GroupNorm) with spatial-softmax keypoints.
    Lerobot,
}

/// The `image_encoder` table of a backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageEncoderConfig {
    /// `"dp"` or `"lerobot"`.
    pub kind: EncoderKind,
    /// Channels of the first ResNet stage (64, torchvision's; a smaller
    /// multiple of 16 makes a CPU-sized trunk with the same layout).
    #[serde(default = "default_width")]
    pub width: i64,
    /// `[h, w]` crop (DP image Push-T: `[76, 76]`; LeRobot Push-T: `[84, 84]`);
    /// none: the whole frame.
    #[serde(default)]
    pub crop: Option<[i64; 2]>,
    /// Per-channel mean and std applied after the crop (default: ImageNet's
    /// for `dp`, as DP's `imagenet_norm`; none for `lerobot`, whose
    /// normaliser runs outside the encoder).
    #[serde(default)]
    pub mean: Option<[f64; 3]>,
    /// See `mean`.
    #[serde(default)]
    pub std: Option<[f64; 3]>,
    /// Map `[0, 1]` to `[-1, 1]` before the crop: DP's image range
    /// normaliser (`get_image_range_normalizer`), which its policies apply
    /// to frames before the encoder. Default: true for `dp`, false for `lerobot`.
    #[serde(default)]
    pub signed_input: Option<bool>,
    /// Spatial-softmax keypoints (`lerobot` only; default 32).
    #[serde(default)]
    pub keypoints: Option<i64>,
    /// DP's observation key of the camera, the name segment under
    /// `obs_encoder.key_model_map` (`dp` only; default `image`, Push-T's).
    #[serde(default)]
    pub camera: Option<String>,
}

fn default_width() -> i64 {
    64
}

impl ImageEncoderConfig {
    /// The reference encoder with its defaults.
    pub fn new(kind: EncoderKind) -> Self {
        ImageEncoderConfig {
            kind,
            width: default_width(),
            crop: None,
            mean: None,
            std: None,
            signed_input: None,
            keypoints: None,
            camera: None,
        }
    }

    /// Width of the feature vector per image: `8·width` (`dp`, 512) or
    /// `2·keypoints` (`lerobot`, 64).
    pub fn feature_dim(&self) -> i64 {
        match self.kind {
            EncoderKind::Dp => self.width * 8,
            EncoderKind::Lerobot => 2 * self.keypoints.unwrap_or(32),
        }
    }

    /// DP's observation key of the camera (`camera`, default `image`).
    pub fn camera_key(&self) -> &str {
        self.camera.as_deref().unwrap_or("image")
    }

    /// Whether the per-step condition is `[state, image]` (LeRobot) rather
    /// than `[image, state]` (DP: RGB keys before low-dim keys).
    pub fn state_first(&self) -> bool {
        self.kind == EncoderKind::Lerobot
    }

    /// Checks the values against an `[h, w]` frame.
    pub fn validate(&self, image_size: [i64; 2]) -> Result<(), VisionError> {
        let refuse = |key, message: String| Err(VisionError::Config { key, message });
        ResNet18::check_width(self.width)?;
        if let Some([h, w]) = self.crop {
            if h < 1 || w < 1 || h > image_size[0] || w > image_size[1] {
                return refuse(
                    "crop",
                    format!(
                        "[{h}, {w}] must fit inside the {}x{} frame (policy.image_size)",
                        image_size[0], image_size[1]
                    ),
                );
            }
        }
        if self.mean.is_some() != self.std.is_some() {
            return refuse("mean", "give both `mean` and `std`, or neither".into());
        }
        if let Some(s) = self.std {
            if s.iter().any(|v| !(*v > 0.0 && v.is_finite())) {
                return refuse(
                    "std",
                    format!("{s:?}: every value must be positive and finite"),
                );
            }
        }
        match self.kind {
            EncoderKind::Dp => {
                if self.keypoints.is_some() {
                    return refuse(
                        "keypoints",
                        "spatial-softmax keypoints are LeRobot's encoder (kind = \"lerobot\"); \
                         DP's pools globally"
                            .into(),
                    );
                }
                if let Some(c) = &self.camera {
                    if c.is_empty() || c.contains('.') {
                        return refuse("camera", format!("{c:?}: a non-empty name without `.`"));
                    }
                }
            }
            EncoderKind::Lerobot => {
                if self.camera.is_some() {
                    return refuse(
                        "camera",
                        "LeRobot's encoder is stored as `rgb_encoder`, whatever the camera; \
                         `camera` names DP's key"
                            .into(),
                    );
                }
                if self.keypoints.is_some_and(|k| k < 1) {
                    return refuse("keypoints", "at least 1".into());
                }
                let [h, w] = self.crop.unwrap_or(image_size);
                if ResNet18::feature_map_size(h, w) == (1, 1) {
                    return refuse(
                        "crop",
                        format!(
                            "a {h}x{w} input leaves ResNet-18 a 1x1 feature map, where every \
                             spatial-softmax keypoint is the same constant (no gradient reaches \
                             the trunk): use frames and crop of at least 33 pixels a side"
                        ),
                    );
                }
            }
        }
        Ok(())
    }
}

/// DP's global average pooling, or LeRobot's spatial softmax and projection.
#[derive(Debug)]
enum Head {
    AvgPool,
    SpatialSoftmax {
        nets: nn::Conv2D,
        /// `[h·w, 2]`: x then y in `[-1, 1]`, numpy's `linspace` on a meshgrid.
        pos_grid: Tensor,
        out: nn::Linear,
        keypoints: i64,
    },
}

/// An image encoder: `[N, 3, H, W]` in `[0, 1]` → `[N, feature_dim]`.
#[derive(Debug)]
pub struct ImageEncoder {
    state_first: bool,
    signed_input: bool,
    crop: Option<Crop>,
    norm: Option<(Tensor, Tensor)>,
    trunk: ResNet18,
    head: Head,
    feature_dim: i64,
    image_size: [i64; 2],
}

/// numpy's `linspace(-1, 1, n)` in f64: `start + i·step`, the last exactly 1.
fn linspace(n: i64) -> Vec<f64> {
    if n == 1 {
        return vec![-1.0];
    }
    let step = 2.0 / (n - 1) as f64;
    let mut v: Vec<f64> = (0..n).map(|i| -1.0 + i as f64 * step).collect();
    v[n as usize - 1] = 1.0;
    v
}

/// LeRobot's `SpatialSoftmax.pos_grid` for an `h`×`w` feature map:
/// `[h·w, 2]`, row-major, x then y, each numpy's `linspace(-1, 1, ·)`.
pub fn keypoint_grid(h: i64, w: i64) -> Tensor {
    let (xs, ys) = (linspace(w), linspace(h));
    let mut grid = Vec::with_capacity((2 * h * w) as usize);
    for y in &ys {
        for x in &xs {
            grid.extend([*x as f32, *y as f32]);
        }
    }
    Tensor::from_slice(&grid).view([h * w, 2])
}

impl ImageEncoder {
    /// Builds the encoder's parameters under `vs` (the backbone's root) for
    /// `image_size` frames.
    pub fn new(
        vs: &nn::Path,
        config: &ImageEncoderConfig,
        image_size: [i64; 2],
    ) -> Result<Self, VisionError> {
        config.validate(image_size)?;
        let device = vs.device();
        let channel = |v: [f64; 3]| {
            Tensor::from_slice(&v.map(|x| x as f32))
                .view([1, 3, 1, 1])
                .to_device(device)
        };
        let stats = match (config.mean, config.std, config.kind) {
            (Some(m), Some(s), _) => Some((m, s)),
            (None, None, EncoderKind::Dp) => Some((IMAGENET_MEAN, IMAGENET_STD)),
            _ => None,
        };
        let norm = stats.map(|(m, s)| (channel(m), channel(s)));
        let random = match config.kind {
            EncoderKind::Dp => RandomCrop::PerImage,
            EncoderKind::Lerobot => RandomCrop::PerBatch,
        };
        let crop = config.crop.map(|size| Crop { size, random });
        let (trunk, head) = match config.kind {
            EncoderKind::Dp => {
                let p = vs / "obs_encoder" / "key_model_map" / config.camera_key();
                (
                    ResNet18::new(&p, config.width, Layout::Torchvision)?,
                    Head::AvgPool,
                )
            }
            EncoderKind::Lerobot => {
                let p = vs / "rgb_encoder";
                let trunk = ResNet18::new(&(&p / "backbone"), config.width, Layout::Sequential)?;
                let keypoints = config.keypoints.unwrap_or(32);
                let [ch, cw] = config.crop.unwrap_or(image_size);
                let (fh, fw) = ResNet18::feature_map_size(ch, cw);
                let pos_grid = keypoint_grid(fh, fw).to_device(device);
                let c = trunk.out_channels();
                let nets = vadf_nn::conv2d(&(&p / "pool" / "nets"), c, keypoints, 1);
                let out = vadf_nn::linear(&(&p / "out"), 2 * keypoints, 2 * keypoints);
                let head = Head::SpatialSoftmax {
                    nets,
                    pos_grid,
                    out,
                    keypoints,
                };
                (trunk, head)
            }
        };
        Ok(ImageEncoder {
            state_first: config.state_first(),
            signed_input: config
                .signed_input
                .unwrap_or(config.kind == EncoderKind::Dp),
            crop,
            norm,
            trunk,
            head,
            feature_dim: config.feature_dim(),
            image_size,
        })
    }

    /// Features per image.
    pub fn feature_dim(&self) -> i64 {
        self.feature_dim
    }

    /// Whether a step's condition is `[state, image]` (LeRobot) rather than
    /// `[image, state]` (DP).
    pub fn state_first(&self) -> bool {
        self.state_first
    }

    /// Encodes `images` `[N, 3, H, W]` float in `[0, 1]` (random crop when
    /// `train`, centre crop otherwise).
    pub fn forward(&self, images: &Tensor, train: bool) -> Result<Tensor, VisionError> {
        let s = images.size();
        let [h, w] = self.image_size;
        if s.len() != 4 || s[1] != 3 || s[2] != h || s[3] != w || s[0] < 1 {
            return Err(VisionError::Shape {
                tensor: "images",
                expected: format!("[N, 3, {h}, {w}] (policy.image_size)"),
                found: format!("{s:?}"),
            });
        }
        if images.kind() != Kind::Float {
            return Err(VisionError::Shape {
                tensor: "images",
                expected: "float32 in [0, 1]".into(),
                found: format!("{:?}", images.kind()),
            });
        }
        let mut x = match &self.crop {
            Some(c) => c.apply(images, train)?,
            None => images.shallow_clone(),
        };
        if self.signed_input {
            x = x * 2.0 - 1.0;
        }
        if let Some((m, sd)) = &self.norm {
            x = (x - m) / sd;
        }
        let f = self.trunk.forward(&x);
        Ok(match &self.head {
            Head::AvgPool => f.adaptive_avg_pool2d([1, 1]).flatten(1, -1),
            Head::SpatialSoftmax {
                nets,
                pos_grid,
                out,
                keypoints,
            } => {
                let k = f.apply(nets);
                let (n, hw) = (k.size()[0], k.size()[2] * k.size()[3]);
                let att = k.reshape([-1, hw]).softmax(-1, Kind::Float);
                let xy = att.matmul(pos_grid).view([n, *keypoints * 2]);
                xy.apply(out).relu()
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unusable_configs_are_refused_naming_the_key() {
        let mut lr = ImageEncoderConfig::new(EncoderKind::Lerobot);
        lr.crop = Some([28, 28]);
        let e = lr.validate([96, 96]).unwrap_err().to_string();
        assert!(e.contains("`crop`") && e.contains("1x1 feature map"), "{e}");
        lr.crop = Some([84, 84]);
        assert!(lr.validate([96, 96]).is_ok());
        lr.crop = Some([100, 84]);
        assert!(lr
            .validate([96, 96])
            .unwrap_err()
            .to_string()
            .contains("fit inside"));
        let mut dp = ImageEncoderConfig::new(EncoderKind::Dp);
        dp.keypoints = Some(32);
        assert!(dp
            .validate([96, 96])
            .unwrap_err()
            .to_string()
            .contains("`keypoints`"));
        dp.keypoints = None;
        dp.width = 24;
        assert!(dp
            .validate([96, 96])
            .unwrap_err()
            .to_string()
            .contains("`width`"));
        dp.width = 64;
        dp.mean = Some([0.5; 3]);
        assert!(dp
            .validate([96, 96])
            .unwrap_err()
            .to_string()
            .contains("both"));
        dp.std = Some([0.0, 1.0, 1.0]);
        assert!(dp
            .validate([96, 96])
            .unwrap_err()
            .to_string()
            .contains("positive"));
    }

    #[test]
    fn feature_map_sizes_are_what_a_forward_gives() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let r = ResNet18::new(&vs.root(), 16, crate::resnet::Layout::Torchvision).unwrap();
        for (h, w) in [(84, 84), (76, 76), (44, 30), (33, 33)] {
            let f = r.forward(&Tensor::zeros(
                [1, 3, h, w],
                (Kind::Float, tch::Device::Cpu),
            ));
            let (fh, fw) = ResNet18::feature_map_size(h, w);
            assert_eq!(f.size(), [1, 128, fh, fw], "{h}x{w}");
        }
    }
}
