#!/usr/bin/env python3
"""Parity fixture for vadf-dp-transformer.

Builds tiny Diffusion Policy TransformerForDiffusion networks in PyTorch,
re-implemented here module for module from DP's
diffusion_policy/model/diffusion/transformer_for_diffusion.py (DP ships no
PyPI package), with the same torch.nn layers, parameter names, masks and
initialisation. Writes, per variant, to tests/fixtures/parity/:

  dpt_<variant>.safetensors   weights under DP policy state_dict names
                              (model.*, incl. the mask buffers and
                              _dummy_variable), plus io.sample, io.timestep,
                              io.cond inputs and io.expected (eval mode)
  dpt_<variant>.json          the constructor arguments

Run from the repository root with the project venv:
  python3 tools/make_dpt_fixture.py
"""
import json
import math
import os

import torch
import torch.nn as nn
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "parity")


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        half = self.dim // 2
        step = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=x.device) * -step)
        arg = x[:, None] * freqs[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


def tlayer(cls, n_emb, n_head, p):
    return cls(
        d_model=n_emb,
        nhead=n_head,
        dim_feedforward=4 * n_emb,
        dropout=p,
        activation="gelu",
        batch_first=True,
        norm_first=True,
    )


class TransformerForDiffusion(nn.Module):
    """Same structure as DP's class (obs-as-condition and encoder-only paths)."""

    def __init__(self, input_dim, output_dim, horizon, n_obs_steps, cond_dim,
                 n_layer, n_head, n_emb, p_drop_emb, p_drop_attn,
                 causal_attn, time_as_cond, n_cond_layers):
        super().__init__()
        self._dummy_variable = nn.Parameter()  # DP's ModuleAttrMixin
        T = horizon if time_as_cond else horizon + 1
        T_cond = (1 if time_as_cond else 0)
        obs_as_cond = cond_dim > 0
        if obs_as_cond:
            assert time_as_cond
            T_cond += n_obs_steps

        self.input_emb = nn.Linear(input_dim, n_emb)
        self.pos_emb = nn.Parameter(torch.zeros(1, T, n_emb))
        self.drop = nn.Dropout(p_drop_emb)
        self.time_emb = SinusoidalPosEmb(n_emb)
        self.cond_obs_emb = nn.Linear(cond_dim, n_emb) if obs_as_cond else None
        self.cond_pos_emb = None
        self.encoder_only = T_cond == 0
        if not self.encoder_only:
            self.cond_pos_emb = nn.Parameter(torch.zeros(1, T_cond, n_emb))
            if n_cond_layers > 0:
                self.encoder = nn.TransformerEncoder(
                    tlayer(nn.TransformerEncoderLayer, n_emb, n_head, p_drop_attn),
                    num_layers=n_cond_layers)
            else:
                self.encoder = nn.Sequential(
                    nn.Linear(n_emb, 4 * n_emb), nn.Mish(), nn.Linear(4 * n_emb, n_emb))
            self.decoder = nn.TransformerDecoder(
                tlayer(nn.TransformerDecoderLayer, n_emb, n_head, p_drop_attn),
                num_layers=n_layer)
        else:
            self.encoder = nn.TransformerEncoder(
                tlayer(nn.TransformerEncoderLayer, n_emb, n_head, p_drop_attn),
                num_layers=n_layer)

        if causal_attn:
            allowed = torch.tril(torch.ones(T, T)) == 1
            self.register_buffer("mask", torch.zeros(T, T).masked_fill(~allowed, float("-inf")))
            if time_as_cond and obs_as_cond:
                t = torch.arange(T)[:, None]
                s = torch.arange(T_cond)[None, :]
                allowed = t >= (s - 1)
                self.register_buffer(
                    "memory_mask",
                    torch.zeros(T, T_cond).masked_fill(~allowed, float("-inf")))
            else:
                self.memory_mask = None
        else:
            self.mask = None
            self.memory_mask = None

        self.ln_f = nn.LayerNorm(n_emb)
        self.head = nn.Linear(n_emb, output_dim)
        self.time_as_cond = time_as_cond
        self.obs_as_cond = obs_as_cond
        self.apply(self._init)

    def _init(self, m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, 0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.MultiheadAttention):
            nn.init.normal_(m.in_proj_weight, 0.0, 0.02)
            nn.init.zeros_(m.in_proj_bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, TransformerForDiffusion):
            nn.init.normal_(m.pos_emb, 0.0, 0.02)
            if m.cond_obs_emb is not None:
                nn.init.normal_(m.cond_pos_emb, 0.0, 0.02)

    def forward(self, sample, timestep, cond=None):
        ts = timestep.expand(sample.shape[0])
        time_emb = self.time_emb(ts).unsqueeze(1)
        x_in = self.input_emb(sample)
        if self.encoder_only:
            tok = torch.cat([time_emb, x_in], dim=1)
            x = self.drop(tok + self.pos_emb[:, : tok.shape[1], :])
            x = self.encoder(src=x, mask=self.mask)[:, 1:, :]
        else:
            c = time_emb
            if self.obs_as_cond:
                c = torch.cat([c, self.cond_obs_emb(cond)], dim=1)
            memory = self.encoder(self.drop(c + self.cond_pos_emb[:, : c.shape[1], :]))
            x = self.drop(x_in + self.pos_emb[:, : x_in.shape[1], :])
            x = self.decoder(tgt=x, memory=memory, tgt_mask=self.mask,
                             memory_mask=self.memory_mask)
        return self.head(self.ln_f(x))


class Policy(nn.Module):
    """Holds the model as `model`, so state_dict keys are DP's `model.*`."""

    def __init__(self, **kw):
        super().__init__()
        self.model = TransformerForDiffusion(**kw)


BASE = dict(input_dim=2, output_dim=2, horizon=6, n_obs_steps=2, cond_dim=3,
            n_layer=2, n_head=2, n_emb=16, p_drop_emb=0.0, p_drop_attn=0.01,
            causal_attn=True, time_as_cond=True, n_cond_layers=0)
VARIANTS = {
    "tiny": BASE,
    "tiny_enc": dict(BASE, n_cond_layers=1),
}


def main():
    os.makedirs(OUT, exist_ok=True)
    for i, (name, cfg) in enumerate(VARIANTS.items()):
        torch.manual_seed(1234 + i)
        policy = Policy(**cfg).eval()
        # Perturb biases and LayerNorms so the check covers them too (DP's
        # init leaves them at 0 / 1, which would hide a missing bias term).
        with torch.no_grad():
            for n, p in policy.named_parameters():
                if p.numel() and ("bias" in n or "norm" in n or "ln_f" in n):
                    p.add_(0.1 * torch.randn_like(p))
        B = 3
        sample = torch.randn(B, cfg["horizon"], cfg["input_dim"])
        timestep = torch.tensor([0, 17, 99], dtype=torch.long)
        cond = torch.randn(B, cfg["n_obs_steps"], cfg["cond_dim"])
        with torch.no_grad():
            expected = policy.model(sample, timestep, cond)
        tensors = {k: v.contiguous() for k, v in policy.state_dict().items()}
        tensors.update({"io.sample": sample, "io.timestep": timestep,
                        "io.cond": cond, "io.expected": expected})
        save_file(tensors, os.path.join(OUT, f"dpt_{name}.safetensors"))
        with open(os.path.join(OUT, f"dpt_{name}.json"), "w") as f:
            json.dump(cfg, f, indent=2, sort_keys=True)
            f.write("\n")
        n_params = sum(p.numel() for p in policy.parameters())
        print(f"dpt_{name}: {n_params} parameters, torch {torch.__version__}")


if __name__ == "__main__":
    main()
