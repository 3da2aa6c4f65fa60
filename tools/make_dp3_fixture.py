#!/usr/bin/env python3
"""Parity fixture for vadf-dp3.

Re-implements DP3's DP3Encoder (PointNetEncoderXYZ with use_layernorm=True,
final_norm='layernorm', out_channels=64; state MLP (64, 64) with ReLU) from
3D-Diffusion-Policy's pointnet_extractor.py with the same module layout, and
takes Diffusion Policy's ConditionalUnet1D from tools/make_parity_fixtures.py
(DP3's `condition_type: film` U-Net is DP's with cond_predict_scale=True), so
state_dict keys are a DP3 policy's `obs_encoder.*` and `model.*`. Fixed seed;
eval mode. The DP3 policy path: features of each obs step (points[:, :To],
agent_pos[:, :To]) -> reshape(B, -1) -> global_cond of the U-Net.

Writes tests/fixtures/parity/dp3_policy.safetensors (weights plus
io.points [B, To, N, 3], io.state [B, To, D], io.sample, io.timestep,
io.cond [B, To*128], io.expected) and dp3_policy.json (dims and U-Net config);
prints the parameter count of DP3's default network for MetaWorld-like dims
(built on the meta device, no memory).

Run from the repository root with the project venv and
scripts/requirements-tools.txt (diffusers, safetensors):
  python3 tools/make_dp3_fixture.py
"""
import json
import sys
import os

import torch
import torch.nn as nn
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_parity_fixtures import ConditionalUnet1D  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "parity")
STATE_DIM = 5
DIMS = dict(state_dim=STATE_DIM, action_dim=3, horizon=4, n_obs_steps=2, n_points=24)
UNET = dict(diffusion_step_embed_dim=8, down_dims=[8, 16], kernel_size=5, n_groups=8)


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
    def __init__(self, d, unet):
        super().__init__()
        self.obs_encoder = DP3Encoder(d["state_dim"])
        self.model = ConditionalUnet1D(
            input_dim=d["action_dim"], global_cond_dim=d["n_obs_steps"] * 128,
            cond_predict_scale=True, **unet)

    def forward(self, points, state, sample, timestep):
        b, to = points.shape[0], DIMS["n_obs_steps"]
        feat = self.obs_encoder(points[:, :to].reshape(b * to, *points.shape[2:]),
                                state[:, :to].reshape(b * to, -1))
        cond = feat.reshape(b, -1)
        return cond, self.model(sample, timestep, global_cond=cond)


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(2024)
    policy = Policy(DIMS, UNET).eval()
    with torch.no_grad():
        # perturb every parameter (norm ones/zeros, zero-free biases) so the
        # check sees each one
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    B, d = 3, DIMS
    points = torch.randn(B, d["n_obs_steps"], d["n_points"], 3)
    state = torch.randn(B, d["n_obs_steps"], d["state_dim"])
    sample = torch.randn(B, d["horizon"], d["action_dim"])
    timestep = torch.tensor([0, 4, 9], dtype=torch.long)
    with torch.no_grad():
        cond, expected = policy(points, state, sample, timestep)
    t = {k: v.contiguous() for k, v in policy.state_dict().items()}
    t.update({"io.points": points, "io.state": state, "io.sample": sample,
              "io.timestep": timestep, "io.cond": cond.contiguous(),
              "io.expected": expected.contiguous()})
    save_file(t, os.path.join(OUT, "dp3_policy.safetensors"))
    meta = dict(DIMS, **UNET, n_parameters=sum(p.numel() for p in policy.parameters()))
    with open(os.path.join(OUT, "dp3_policy.json"), "w") as f:
        json.dump(meta, f, indent=2, sort_keys=True)
        f.write("\n")
    print("dp3_policy:", meta["n_parameters"], "parameters")
    with torch.device("meta"):
        full = Policy(dict(DIMS, state_dim=9, action_dim=4),
                      dict(diffusion_step_embed_dim=128, down_dims=[512, 1024, 2048],
                           kernel_size=5, n_groups=8))
    print("DP3 default (agent_pos 9, action 4, 2 obs steps):",
          sum(p.numel() for p in full.parameters()), "parameters")


if __name__ == "__main__":
    main()
