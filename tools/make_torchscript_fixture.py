#!/usr/bin/env python3
"""Fixture for vadf-torchscript.

Exports, with a fixed seed, to tests/fixtures/torchscript/:
  eps_mlp.pt          a tiny scripted MLP epsilon-network
                      forward(noisy [B,H,A], timestep [B] int64, cond [B,C]) -> [B,H,A]
  obs_encoder.pt      a tiny scripted observation encoder [B,To,D] -> [B,C]
  bad_shape.pt        an epsilon-network returning [B, H*A] (for the error path)
  io.safetensors      inputs and the expected outputs (eval mode):
                      sample, timestep, obs, cond (= obs flattened), expected,
                      cond_enc (= obs_encoder(obs)), expected_enc
  dims.json           H, A, To, D, C

Run from the repository root with the project venv:
  python3 tools/make_torchscript_fixture.py
"""
import json
import math
import os

import torch
import torch.nn as nn
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "torchscript")
H, A, TO, D = 4, 2, 2, 3
C = TO * D
T_EMB = 8


class EpsMlp(nn.Module):
    def __init__(self, horizon: int, action_dim: int, cond_dim: int, hidden: int = 32):
        super().__init__()
        self.horizon = horizon
        self.action_dim = action_dim
        self.t_emb = T_EMB
        self.net = nn.Sequential(
            nn.Linear(horizon * action_dim + T_EMB + cond_dim, hidden),
            nn.Mish(),
            nn.Linear(hidden, hidden),
            nn.Mish(),
            nn.Linear(hidden, horizon * action_dim),
        )

    def forward(self, noisy: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        half = self.t_emb // 2
        freqs = torch.exp(torch.arange(half, device=noisy.device).to(noisy.dtype) * (-math.log(10000.0) / (half - 1)))
        arg = timestep.to(noisy.dtype)[:, None] * freqs[None, :]
        temb = torch.cat([arg.sin(), arg.cos()], dim=-1)
        x = torch.cat([noisy.flatten(1), temb, cond], dim=-1)
        return self.net(x).view(-1, self.horizon, self.action_dim)


class BadShape(nn.Module):
    def __init__(self, horizon: int, action_dim: int, cond_dim: int):
        super().__init__()
        self.inner = EpsMlp(horizon, action_dim, cond_dim)

    def forward(self, noisy: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.inner(noisy, timestep, cond).flatten(1)


class ObsEncoder(nn.Module):
    def __init__(self, n_obs_steps: int, state_dim: int, out_dim: int):
        super().__init__()
        self.lin = nn.Linear(n_obs_steps * state_dim, out_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.lin(obs.flatten(1)))


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(7)
    net = torch.jit.script(EpsMlp(H, A, C).eval())
    enc_out = 5
    net_enc = torch.jit.script(EpsMlp(H, A, enc_out).eval())
    enc = torch.jit.script(ObsEncoder(TO, D, enc_out).eval())
    bad = torch.jit.script(BadShape(H, A, C).eval())
    net.save(os.path.join(OUT, "eps_mlp.pt"))
    net_enc.save(os.path.join(OUT, "eps_mlp_enc.pt"))
    enc.save(os.path.join(OUT, "obs_encoder.pt"))
    bad.save(os.path.join(OUT, "bad_shape.pt"))
    B = 3
    sample = torch.randn(B, H, A)
    timestep = torch.tensor([0, 42, 99], dtype=torch.long)
    obs = torch.randn(B, TO, D)
    cond = obs.flatten(1).clone()
    with torch.no_grad():
        expected = net(sample, timestep, cond)
        cond_enc = enc(obs)
        expected_enc = net_enc(sample, timestep, cond_enc)
    save_file(
        {"sample": sample, "timestep": timestep, "obs": obs, "cond": cond,
         "expected": expected, "cond_enc": cond_enc, "expected_enc": expected_enc},
        os.path.join(OUT, "io.safetensors"),
    )
    with open(os.path.join(OUT, "dims.json"), "w") as f:
        json.dump({"horizon": H, "action_dim": A, "n_obs_steps": TO, "state_dim": D,
                   "cond_dim": C, "encoder_dim": enc_out}, f, indent=2)
        f.write("\n")
    print("wrote", sorted(os.listdir(OUT)), "torch", torch.__version__)


if __name__ == "__main__":
    main()
