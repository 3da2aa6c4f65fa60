//! torchvision's ResNet-18 trunk (`torchvision.models.resnet18`, `fc`
//! removed), every BatchNorm replaced by `GroupNorm(channels / 16, channels)`
//! as Diffusion Policy's `replace_bn_with_gn` and LeRobot's
//! `use_group_norm` do. Parameter names follow the caller's layout
//! ([`Layout`]): torchvision's attribute names (DP) or the indices of
//! `nn.Sequential(*list(resnet.children())[:-2])` (LeRobot).
use tch::nn;
use tch::Tensor;

use crate::VisionError;

/// How the trunk's modules are named.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// torchvision's names: `conv1`, `bn1`, `layer1` … `layer4`.
    Torchvision,
    /// LeRobot's `nn.Sequential` of the children without avgpool and fc:
    /// `0` (conv1), `1` (bn1), `4` … `7` (layer1 … layer4).
    Sequential,
}

impl Layout {
    fn stem(self) -> (&'static str, &'static str) {
        match self {
            Layout::Torchvision => ("conv1", "bn1"),
            Layout::Sequential => ("0", "1"),
        }
    }

    fn layer(self, i: usize) -> String {
        match self {
            Layout::Torchvision => format!("layer{}", i + 1),
            Layout::Sequential => (i + 4).to_string(),
        }
    }
}

/// Channels GroupNorm puts in one group (DP's and LeRobot's `// 16`).
pub const CHANNELS_PER_GROUP: i64 = 16;

/// torchvision's initialisation: `kaiming_normal_(mode="fan_out",
/// nonlinearity="relu")` on every convolution, no bias.
fn conv(vs: &nn::Path, cin: i64, cout: i64, k: i64, stride: i64, padding: i64) -> nn::Conv2D {
    let fan_out = (cout * k * k) as f64;
    nn::conv2d(
        vs,
        cin,
        cout,
        k,
        nn::ConvConfig {
            stride,
            padding,
            bias: false,
            ws_init: nn::Init::Randn {
                mean: 0.,
                stdev: (2.0 / fan_out).sqrt(),
            },
            ..Default::default()
        },
    )
}

/// `GroupNorm(c / 16, c)`, weight 1 and bias 0.
fn norm(vs: &nn::Path, c: i64) -> nn::GroupNorm {
    nn::group_norm(vs, c / CHANNELS_PER_GROUP, c, Default::default())
}

/// torchvision's `BasicBlock`.
#[derive(Debug)]
struct BasicBlock {
    conv1: nn::Conv2D,
    bn1: nn::GroupNorm,
    conv2: nn::Conv2D,
    bn2: nn::GroupNorm,
    downsample: Option<(nn::Conv2D, nn::GroupNorm)>,
}

impl BasicBlock {
    fn new(vs: &nn::Path, cin: i64, cout: i64, stride: i64) -> Self {
        let downsample = (stride != 1 || cin != cout).then(|| {
            let d = vs / "downsample";
            (
                conv(&(&d / 0), cin, cout, 1, stride, 0),
                norm(&(&d / 1), cout),
            )
        });
        BasicBlock {
            conv1: conv(&(vs / "conv1"), cin, cout, 3, stride, 1),
            bn1: norm(&(vs / "bn1"), cout),
            conv2: conv(&(vs / "conv2"), cout, cout, 3, 1, 1),
            bn2: norm(&(vs / "bn2"), cout),
            downsample,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        // in place, as torchvision's `ReLU(inplace=True)`: no extra activation buffer
        let out = x.apply(&self.conv1).apply(&self.bn1).relu_();
        let out = out.apply(&self.conv2).apply(&self.bn2);
        let identity = match &self.downsample {
            Some((c, n)) => x.apply(c).apply(n),
            None => x.shallow_clone(),
        };
        (out + identity).relu_()
    }
}

/// ResNet-18 without its pooling and classifier: `[N, 3, H, W]` →
/// `[N, 8·width, ⌈H/32⌉, ⌈W/32⌉]`.
#[derive(Debug)]
pub struct ResNet18 {
    conv1: nn::Conv2D,
    bn1: nn::GroupNorm,
    layers: Vec<BasicBlock>,
    width: i64,
}

impl ResNet18 {
    /// Checks a first-stage width: a positive multiple of 16, so every
    /// GroupNorm has whole groups (torchvision: 64).
    pub fn check_width(width: i64) -> Result<(), VisionError> {
        if width < CHANNELS_PER_GROUP || width % CHANNELS_PER_GROUP != 0 {
            return Err(VisionError::Config {
                key: "width",
                message: format!(
                    "{width}: the first stage's channels must be a positive multiple of \
                     {CHANNELS_PER_GROUP} (GroupNorm groups of {CHANNELS_PER_GROUP}); \
                     torchvision's ResNet-18 has 64"
                ),
            });
        }
        Ok(())
    }

    /// The trunk under `vs` with `width` channels in its first stage ([`ResNet18::check_width`]).
    pub fn new(vs: &nn::Path, width: i64, layout: Layout) -> Result<Self, VisionError> {
        Self::check_width(width)?;
        let (c1, n1) = layout.stem();
        let mut layers = Vec::with_capacity(8);
        let mut cin = width;
        for stage in 0..4 {
            let cout = width << stage;
            let l = vs / layout.layer(stage);
            let stride = if stage == 0 { 1 } else { 2 };
            layers.push(BasicBlock::new(&(&l / 0), cin, cout, stride));
            layers.push(BasicBlock::new(&(&l / 1), cout, cout, 1));
            cin = cout;
        }
        Ok(ResNet18 {
            conv1: conv(&(vs / c1), 3, width, 7, 2, 3),
            bn1: norm(&(vs / n1), width),
            layers,
            width,
        })
    }

    /// Channels of the feature map (512 for torchvision's widths).
    pub fn out_channels(&self) -> i64 {
        self.width * 8
    }

    /// Spatial size of the feature map of an `h`×`w` input (what LeRobot's
    /// `get_output_shape` finds with a dummy forward).
    pub fn feature_map_size(h: i64, w: i64) -> (i64, i64) {
        // conv1 (k 7, s 2, p 3), maxpool (k 3, s 2, p 1), three stride-2 stages (k 3, p 1)
        let down = |x: i64| (x - 1) / 2 + 1;
        let mut s = (h, w);
        for _ in 0..5 {
            s = (down(s.0), down(s.1));
        }
        s
    }

    /// The feature map of `x` `[N, 3, H, W]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.apply(&self.conv1).apply(&self.bn1).relu_().max_pool2d(
            [3, 3],
            [2, 2],
            [1, 1],
            [1, 1],
            false,
        );
        for b in &self.layers {
            h = b.forward(&h);
        }
        h
    }
}
