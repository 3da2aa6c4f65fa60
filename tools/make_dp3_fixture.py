#!/usr/bin/env python3
"""Parity fixture for vadf-dp3's observation encoder.

Re-implements DP3's DP3Encoder (PointNetEncoderXYZ with use_layernorm=True,
final_norm='layernorm', out_channels=64; state MLP (64, 64) with ReLU) from
3D-Diffusion-Policy's pointnet_extractor.py with the same module layout, so
state_dict keys are DP3's `obs_encoder.*`. Fixed seed; eval mode.

Writes tests/fixtures/parity/dp3_encoder.safetensors with the weights plus
io.points [M, N, 3], io.state [M, D] and io.expected [M, 128].

Run from the repository root with the project venv:
  python3 tools/make_dp3_fixture.py
"""
import os

import torch
import torch.nn as nn
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "parity")
STATE_DIM = 5


class PointNetEncoderXYZ(nn.Module):
    def __init__(self, out_channels=64):
        super().__init__()
        c = [3, 64, 128, 256]
        layers = []
        for i in range(3):
            layers += [nn.Linear(c[i], c[i + 1]), nn.LayerNorm(c[i + 1]), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(256, out_channels), nn.LayerNorm(out_channels))

    def forward(self, x):
        return self.final_projection(torch.max(self.mlp(x), 1)[0])


class DP3Encoder(nn.Module):
    def __init__(self, state_dim, out_channels=64, state_mlp_size=(64, 64)):
        super().__init__()
        self.extractor = PointNetEncoderXYZ(out_channels)
        self.state_mlp = nn.Sequential(
            nn.Linear(state_dim, state_mlp_size[0]), nn.ReLU(),
            nn.Linear(state_mlp_size[0], state_mlp_size[1]))

    def forward(self, points, state):
        return torch.cat([self.extractor(points), self.state_mlp(state)], dim=-1)


class Policy(nn.Module):
    def __init__(self):
        super().__init__()
        self.obs_encoder = DP3Encoder(STATE_DIM)


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(2024)
    policy = Policy().eval()
    with torch.no_grad():
        # move LayerNorm affine params off 1/0 so the check covers them
        for n, p in policy.named_parameters():
            if p.dim() == 1:
                p.add_(0.1 * torch.randn_like(p))
    points = torch.randn(4, 32, 3)
    state = torch.randn(4, STATE_DIM)
    with torch.no_grad():
        expected = policy.obs_encoder(points, state)
    t = {k: v.contiguous() for k, v in policy.state_dict().items()}
    t.update({"io.points": points, "io.state": state, "io.expected": expected})
    save_file(t, os.path.join(OUT, "dp3_encoder.safetensors"))
    print("dp3_encoder:", sum(p.numel() for p in policy.parameters()), "parameters")


if __name__ == "__main__":
    main()
