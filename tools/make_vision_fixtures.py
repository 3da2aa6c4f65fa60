#!/usr/bin/env python3
"""Parity fixtures and reference parameter counts for vadf-vision.

- DP's image encoder: Diffusion Policy's MultiImageObsEncoder for the image
  Push-T config, transcribed (DP has no PyPI package) around the real
  torchvision ResNet-18: `resnet18(weights=None)`, `fc = Identity()`,
  BatchNorm2d -> GroupNorm(c // 16, c) (DP's replace_bn_with_gn), centre crop
  to 76x76 at eval (torchvision CenterCrop, as DP's CropRandomizer in eval),
  ImageNet Normalize, fed frames in [-1, 1] as DP's policy does (its image
  range normaliser). Names: `obs_encoder.key_model_map.image.*`.
- LeRobot's encoder: the real `lerobot.policies.diffusion.modeling_diffusion
  .DiffusionRgbEncoder` (lerobot 0.4.4 on torch 2.13, see
  scripts/reference-py.sh), crop 84x84, 32 keypoints, GroupNorm. Names:
  `diffusion.rgb_encoder.*`.

Weights are not stored (ResNet-18 is 45 MB): every parameter is filled by a
rule both sides compute, in the state_dict's order (`rule_fill` here,
`fill_by_rule` in backbones/vision/tests/parity.rs). The fixture stores the
reference's parameter names and shapes, the input frames and, per
encoder, the eval-mode output. It checks tools/vision_reference.py (the transcription the bench's
PyTorch side uses) against the real modules, and prints the reference parameter counts
of DP's image Push-T DP-C policy (encoder + ConditionalUnet1D(global_cond
(512 + 2) * 2)) and of LeRobot's DiffusionPolicy at its diffusion_pusht
settings, which examples/configs/dp-image-pusht.toml and
lerobot-diffusion-pusht.toml state and the tests check.

Run from the repository root:
  PYTHONPATH=$(bash scripts/reference-py.sh) .venv/bin/python tools/make_vision_fixtures.py
"""
import json
import math
import pathlib
import os
import sys
import types

import torch
import torch.nn as nn
import torchvision
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dp_reference import ConditionalUnet1D  # noqa: E402
import vision_reference  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "parity")
IMAGE = (96, 96)
N = 2


def import_lerobot_diffusion():
    """lerobot.policies' __init__ imports every policy (groot needs other
    transformers); load the package path without it, then the diffusion policy."""
    import lerobot

    pkg = types.ModuleType("lerobot.policies")
    pkg.__path__ = [os.path.join(os.path.dirname(lerobot.__file__), "policies")]
    sys.modules["lerobot.policies"] = pkg
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy, DiffusionRgbEncoder

    return FeatureType, PolicyFeature, DiffusionConfig, DiffusionPolicy, DiffusionRgbEncoder


def replace_bn_with_gn(module, features_per_group=16):
    """DP's diffusion_policy/model/vision/model_getter + common/pytorch_util replace_submodules."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(child.num_features // features_per_group, child.num_features))
        else:
            replace_bn_with_gn(child, features_per_group)
    return module


class DpImageEncoder(nn.Module):
    """MultiImageObsEncoder with one rgb key `image`, crop_shape (76, 76),
    use_group_norm, imagenet_norm, in eval mode (centre crop)."""

    def __init__(self, crop=(76, 76)):
        super().__init__()
        rgb = torchvision.models.resnet18(weights=None)
        rgb.fc = nn.Identity()
        self.key_model_map = nn.ModuleDict({"image": replace_bn_with_gn(rgb)})
        self.crop = torchvision.transforms.CenterCrop(crop)
        self.norm = torchvision.transforms.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])

    def forward(self, x):
        return self.key_model_map["image"](self.norm(self.crop(x)))


def rule_fill(module):
    """The shared deterministic weights: parameter i (state_dict order) of n
    elements gets sin(0.7 j + 0.3 i) for j < n, in float64, scaled: 1-D
    `weight`s of norms 1 + 0.2 v, biases 0.1 v, others 1.5 v / sqrt(fan_in)."""
    with torch.no_grad():
        for i, (name, p) in enumerate(module.named_parameters()):
            n = p.numel()
            v = torch.sin(torch.arange(n, dtype=torch.float64) * 0.7 + 0.3 * i)
            if p.dim() == 1 and name.endswith("weight"):
                v = 1.0 + 0.2 * v
            elif p.dim() == 1:
                v = 0.1 * v
            else:
                v = 1.5 * v / math.sqrt(n // p.shape[0])
            p.copy_(v.view(p.shape).to(torch.float32))


def shapes(module, prefix=""):
    """[name, shape] of every parameter, in the order `rule_fill` fills them."""
    return [[prefix + k, list(v.shape)] for k, v in module.named_parameters()]


def lerobot_config(classes, **kw):
    FeatureType, PolicyFeature, DiffusionConfig, _, _ = classes
    return DiffusionConfig(
        input_features={
            "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *IMAGE)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        crop_shape=(84, 84),
        **kw,
    )


POLICY = dict(horizon=8, n_obs_steps=2, n_action_steps=4)
UNET = dict(diffusion_step_embed_dim=16, down_dims=[16, 32], kernel_size=5, n_groups=8)


def policy_fixtures(classes, frames):
    """Whole image policies for the importers: DP's (MultiImageObsEncoder +
    ConditionalUnet1D, global_cond = [image features, agent_pos] per step) and
    LeRobot's real DiffusionPolicy (global_cond = [state, image features]),
    small U-Nets, rule weights, one noise prediction each. LeRobot's
    config.json is the one `_save_pretrained` writes; its model.safetensors
    (45 MB) is rebuilt by the test from the names and the rule."""
    b, to = 2, POLICY["n_obs_steps"]
    g = torch.Generator().manual_seed(5)
    sample = torch.randn((b, POLICY["horizon"], 2), generator=g)
    timestep = torch.tensor([3, 71], dtype=torch.int64)
    state = torch.randn((b, to, 2), generator=g)  # normalised, as the network sees it
    images = frames.repeat(2, 1, 1, 1)[: b * to].reshape(b, to, 3, *IMAGE)
    images[1] = images[1].flip(-1)
    # DP
    enc = DpImageEncoder().eval()
    rule_fill(enc)
    unet = ConditionalUnet1D(input_dim=2, global_cond_dim=(512 + 2) * to, cond_predict_scale=True, **UNET).eval()
    rule_fill(unet)
    with torch.no_grad():
        feats = enc(images.reshape(b * to, 3, *IMAGE) * 2 - 1).reshape(b, to, -1)
        dp_out = unet(sample, timestep, global_cond=torch.cat([feats, state], -1).reshape(b, -1))
    # LeRobot
    cfg = lerobot_config(classes, **POLICY, **{k: v for k, v in UNET.items()})
    policy = classes[3](cfg).eval()
    rule_fill(policy)
    with torch.no_grad():
        batch = {"observation.state": state, "observation.images": images.unsqueeze(2)}
        cond = policy.diffusion._prepare_global_conditioning(batch)
        lr_out = policy.diffusion.unet(sample, timestep, global_cond=cond)
    lr_dir = os.path.join(OUT, "..", "import", "lerobot-image")
    os.makedirs(lr_dir, exist_ok=True)
    cfg._save_pretrained(pathlib.Path(lr_dir))
    tensors = {"policy.sample": sample, "policy.timestep": timestep, "policy.state": state,
               "policy.images": images.contiguous(), "dp_policy.expected": dp_out.contiguous(),
               "lerobot_policy.expected": lr_out.contiguous()}
    meta = {"dp_policy": {"obs_encoder": shapes(enc.key_model_map, "obs_encoder.key_model_map."),
                          "model": shapes(unet, "model.")},
            "lerobot_policy": {"policy": shapes(policy)}}
    return tensors, meta


def check_transcription(dp, lr, frames):
    """tools/vision_reference.py (the bench's PyTorch side, no torchvision or
    lerobot needed) has the real modules' names and outputs on their weights."""
    ref_dp = vision_reference.DpImageEncoder(crop=(76, 76)).eval()
    ref_dp.load_state_dict(dp.state_dict(), strict=True)
    ref_lr = vision_reference.LerobotRgbEncoder(IMAGE, crop=(84, 84), keypoints=32).eval()
    ref_lr.load_state_dict(lr.state_dict(), strict=True)
    with torch.no_grad():
        for ours, real, x in [(ref_dp, dp, frames * 2 - 1), (ref_lr, lr, frames)]:
            err = (ours(x) - real(x)).abs().max().item()
            assert err <= 1e-6, f"vision_reference.{type(ours).__name__} differs by {err}"


def main():
    torch.manual_seed(0)
    classes = import_lerobot_diffusion()
    frames = torch.rand(N, 3, *IMAGE)

    dp = DpImageEncoder().eval()
    rule_fill(dp)
    lr = classes[4](lerobot_config(classes)).eval()
    rule_fill(lr)
    with torch.no_grad():
        # DP's policy normalises frames to [-1, 1] (get_image_range_normalizer) before the encoder
        dp_out = dp(frames * 2 - 1)
        lr_out = lr(frames)
    check_transcription(dp, lr, frames)
    tensors = {
        "frames": frames.contiguous(),
        "dp.expected": dp_out.contiguous(),
        "lerobot.expected": lr_out.contiguous(),
    }
    meta = {
        "image_size": list(IMAGE),
        "dp": {"crop": [76, 76], "params": shapes(dp.key_model_map, "obs_encoder.key_model_map.")},
        "lerobot": {"crop": [84, 84], "keypoints": 32, "params": shapes(lr, "diffusion.rgb_encoder."),
                    "buffers": {"diffusion.rgb_encoder.pool.pos_grid": lr.pool.pos_grid.tolist()}},
    }
    os.makedirs(OUT, exist_ok=True)
    more, more_meta = policy_fixtures(classes, frames)
    tensors.update(more)
    meta.update(more_meta)
    save_file(tensors, os.path.join(OUT, "vision_encoders.safetensors"))
    with open(os.path.join(OUT, "vision_encoders.json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")

    # Reference parameter counts, on the meta device (no memory).
    with torch.device("meta"):
        enc = DpImageEncoder()
        unet = ConditionalUnet1D(input_dim=2, global_cond_dim=(512 + 2) * 2, diffusion_step_embed_dim=128,
                                 down_dims=[512, 1024, 2048], kernel_size=5, n_groups=8, cond_predict_scale=True)
        dp_total = sum(p.numel() for p in enc.parameters()) + sum(p.numel() for p in unet.parameters())
        policy = classes[3](lerobot_config(classes))
        lr_total = sum(p.numel() for p in policy.parameters())
    print(f"DP image Push-T DP-C (MultiImageObsEncoder + ConditionalUnet1D): {dp_total:,} parameters")
    print(f"LeRobot diffusion_pusht (DiffusionPolicy, crop 84x84): {lr_total:,} parameters")


if __name__ == "__main__":
    main()
