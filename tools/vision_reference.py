"""The image encoders of Diffusion Policy and LeRobot in plain PyTorch, for
`vadf bench denoiser` (tools/bench_torch_denoiser.py), which runs in the
project venv without torchvision or lerobot.

Transcribed from torchvision 0.28 `models/resnet.py` (resnet18: BasicBlock,
[2, 2, 2, 2]; `fc` dropped), with every BatchNorm2d as GroupNorm(c // 16, c)
(DP's replace_bn_with_gn, LeRobot's use_group_norm), DP's
MultiImageObsEncoder eval path (centre crop, ImageNet Normalize) and
LeRobot's DiffusionRgbEncoder (SpatialSoftmax, Linear, ReLU). Eval-mode only.
tools/make_vision_fixtures.py asserts that these give the real torchvision /
lerobot modules' outputs on the same weights, and that their state_dict
names are the same. `width` is the first stage's channels (torchvision: 64).
"""
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def gn(c):
    return nn.GroupNorm(c // 16, c)


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = gn(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = gn(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), gn(cout))

    def forward(self, x):
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """torchvision's layout (conv1, bn1, relu, maxpool, layer1..4, avgpool), no fc."""

    def __init__(self, width=64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = gn(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = width
        for i in range(4):
            cout = width << i
            stride = 1 if i == 0 else 2
            setattr(self, f"layer{i + 1}", nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)))
            cin = cout
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))

    def features(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x):
        return torch.flatten(self.avgpool(self.features(x)), 1)


def centre_crop(x, size):
    h, w = x.shape[-2:]
    top, left = int(round((h - size[0]) / 2.0)), int(round((w - size[1]) / 2.0))
    return x[..., top:top + size[0], left:left + size[1]]


IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]


def channel_norm(mean, std):
    """torchvision's Normalize, or the identity for mean None."""
    if mean is None:
        return lambda x: x
    m, s = torch.tensor(mean).view(1, 3, 1, 1), torch.tensor(std).view(1, 3, 1, 1)
    return lambda x: (x - m) / s


class DpImageEncoder(nn.Module):
    """DP's MultiImageObsEncoder for one rgb key, eval: frames in [-1, 1]
    (DP's range normaliser runs before it), centre crop, ImageNet Normalize."""

    def __init__(self, camera="image", width=64, crop=None, mean=IMAGENET_MEAN, std=IMAGENET_STD):
        super().__init__()
        self.key_model_map = nn.ModuleDict({camera: ResNet18(width)})
        self.camera, self.crop, self.norm = camera, crop, channel_norm(mean, std)

    def forward(self, x):
        if self.crop is not None:
            x = centre_crop(x, self.crop)
        return self.key_model_map[self.camera](self.norm(x))


class SpatialSoftmax(nn.Module):
    def __init__(self, input_shape, num_kp):
        super().__init__()
        c, self._h, self._w = input_shape
        self.nets = nn.Conv2d(c, num_kp, kernel_size=1)
        self._k = num_kp
        pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, self._w), np.linspace(-1.0, 1.0, self._h))
        pos_x = torch.from_numpy(pos_x.reshape(self._h * self._w, 1)).float()
        pos_y = torch.from_numpy(pos_y.reshape(self._h * self._w, 1)).float()
        self.register_buffer("pos_grid", torch.cat([pos_x, pos_y], dim=1))

    def forward(self, f):
        f = self.nets(f).reshape(-1, self._h * self._w)
        return (F.softmax(f, dim=-1) @ self.pos_grid).view(-1, self._k, 2)


class LerobotRgbEncoder(nn.Module):
    """LeRobot's DiffusionRgbEncoder, eval: centre crop, the ResNet-18 trunk
    as `backbone` (children without avgpool and fc), spatial softmax, Linear, ReLU."""

    def __init__(self, image_hw, width=64, crop=None, keypoints=32, mean=None, std=None):
        super().__init__()
        self.norm = channel_norm(mean, std)
        r = ResNet18(width)
        self.backbone = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1, r.layer2, r.layer3, r.layer4)
        self.crop = crop
        h, w = crop if crop is not None else image_hw
        with torch.no_grad():
            fmap = self.backbone(torch.zeros(1, 3, h, w)).shape[1:]
        self.pool = SpatialSoftmax(fmap, keypoints)
        self.out = nn.Linear(keypoints * 2, keypoints * 2)
        self.relu = nn.ReLU()

    def forward(self, x):
        if self.crop is not None:
            x = centre_crop(x, self.crop)
        x = self.norm(x)
        return self.relu(self.out(torch.flatten(self.pool(self.backbone(x)), start_dim=1)))
