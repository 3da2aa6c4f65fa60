#!/usr/bin/env python3
"""PyTorch-eager side of `vadf bench denoiser`.

`vadf bench denoiser CONFIG` writes its network's weights (DP state_dict
names) to a safetensors file and a JSON spec, runs

    python3 tools/bench_torch_denoiser.py SPEC.json

and reads one JSON object from stdout. This script builds the same network
from tools/dp_reference.py (the transcription of Diffusion Policy's
ConditionalUnet1D), loads those weights strictly, sets torch's intra-op
thread count to the spec's (tch's), and times, under torch.no_grad():

- `forward b=B`: obs -> global_cond (DP's flatten; for an image policy the
  frames through the image encoder, joined per step as DP / LeRobot join
  them) + one U-Net forward, batch B;
- `encode b=B (F frames)`: the global condition alone (image policies);
- `chunk NAME`: one reverse process of n_d steps at batch 1, as DP's
  conditional_sample: set_timesteps, then per step U-Net + scheduler.step,
  with diffusers' DDPMScheduler / DDIMScheduler when diffusers is installed,
  else the same arithmetic written out below.

Each case: `warmup` untimed runs, then the median of `iters` timed runs
(time.perf_counter), exactly as src/bench.rs's median_ms.

Spec keys: weights, unet (ConditionalUnet1D kwargs), horizon, action_dim,
state_dim, n_obs_steps, threads, forward [{case, batch, iters, warmup}],
chunks [{case, scheduler: ddpm|ddim, n_d, iters, warmup, noise: {...}}],
encode [{case, batch, iters, warmup}], image_encoder (null, or {config: the
backbone's image_encoder table, image_size, state_first, feature_dim}: the
encoder of tools/vision_reference.py, eval mode, its weights the ones under
`obs_encoder.` / `rgb_encoder.`).
"""
import json
import math
import os
import sys
import time

import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dp_reference import ConditionalUnet1D  # noqa: E402
import vision_reference  # noqa: E402

try:
    from diffusers import DDIMScheduler, DDPMScheduler
    HAVE_DIFFUSERS = True
except ImportError:  # the arithmetic below stands in
    HAVE_DIFFUSERS = False


def median_ms(warmup, iters, f):
    for _ in range(warmup):
        f()
    times = []
    for _ in range(max(iters, 1)):
        t0 = time.perf_counter()
        f()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2]


NOISE_KEYS = ["num_train_timesteps", "beta_start", "beta_end", "beta_schedule", "clip_sample",
              "clip_sample_range", "prediction_type", "steps_offset", "timestep_spacing"]


class PlainScheduler:
    """DDPM (fixed_small) / DDIM (eta = 0) of diffusers, leading spacing, for
    when diffusers is missing: same operations per step."""

    def __init__(self, kind, cfg):
        k = cfg.get("num_train_timesteps", 100)
        if cfg.get("beta_schedule", "squaredcos_cap_v2") == "linear":
            betas = torch.linspace(cfg.get("beta_start", 1e-4), cfg.get("beta_end", 0.02), k)
        else:
            f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
            betas = torch.tensor([min(1 - f((i + 1) / k) / f(i / k), 0.999) for i in range(k)],
                                 dtype=torch.float32)
        self.kind, self.k, self.cfg = kind, k, cfg
        self.ac = torch.cumprod(1.0 - betas, dim=0)

    def set_timesteps(self, n):
        self.n = n
        self.timesteps = torch.arange(0, n).flip(0) * (self.k // n)

    def step(self, mo, t, x):
        t = int(t)
        prev = t - self.k // self.n
        a_t = self.ac[t]
        a_p = self.ac[prev] if prev >= 0 else torch.tensor(1.0)
        b_t = 1 - a_t
        if self.cfg.get("prediction_type", "epsilon") == "epsilon":
            x0 = (x - b_t ** 0.5 * mo) / a_t ** 0.5
            eps = mo
        else:
            x0 = mo
            eps = (x - a_t ** 0.5 * mo) / b_t ** 0.5
        if self.cfg.get("clip_sample", True):
            r = self.cfg.get("clip_sample_range", 1.0)
            x0 = x0.clamp(-r, r)
        if self.kind == "ddim":
            return a_p ** 0.5 * x0 + (1 - a_p) ** 0.5 * eps
        cur_a = a_t / a_p
        cur_b = 1 - cur_a
        prev_x = (a_p ** 0.5 * cur_b / b_t) * x0 + (cur_a ** 0.5 * (1 - a_p) / b_t) * x
        if t > 0:
            var = ((1 - a_p) / (1 - a_t) * cur_b).clamp(min=1e-20)
            prev_x = prev_x + var ** 0.5 * torch.randn_like(x)
        return prev_x


def make_scheduler(kind, noise):
    cfg = {k: v for k, v in noise.items() if k in NOISE_KEYS}
    if HAVE_DIFFUSERS:
        if kind == "ddpm":
            return DDPMScheduler(variance_type=noise.get("variance_type", "fixed_small"), **cfg)
        return DDIMScheduler(set_alpha_to_one=noise.get("set_alpha_to_one", True), **cfg)
    return PlainScheduler(kind, cfg)


class Condition(torch.nn.Module):
    """The global condition: DP's flatten of the state, or for an image policy
    the encoder's features of each step's frame joined with its state."""

    def __init__(self, spec):
        super().__init__()
        self.to, self.e = spec["n_obs_steps"], spec.get("image_encoder")
        if self.e is None:
            return
        c = self.e["config"]
        mean, std = c.get("mean"), c.get("std")
        self.signed = c.get("signed_input")
        if c["kind"] == "dp":
            if mean is None:
                mean, std = vision_reference.IMAGENET_MEAN, vision_reference.IMAGENET_STD
            self.signed = True if self.signed is None else self.signed
            self.obs_encoder = vision_reference.DpImageEncoder(c.get("camera") or "image", c["width"], c.get("crop"), mean, std)
        else:
            self.rgb_encoder = vision_reference.LerobotRgbEncoder(self.e["image_size"], c["width"], c.get("crop"),
                                                                  c.get("keypoints") or 32, mean, std)

    def forward(self, obs, images):
        b = obs.shape[0]
        if self.e is None:
            return obs[:, :self.to].reshape(b, -1)
        x = images[:, :self.to].reshape(b * self.to, *images.shape[2:])
        if self.signed:
            x = x * 2 - 1  # DP's image range normaliser
        encoder = self.obs_encoder if self.e["config"]["kind"] == "dp" else self.rgb_encoder
        f = encoder(x).reshape(b, self.to, -1)
        parts = [obs[:, :self.to], f] if self.e["state_first"] else [f, obs[:, :self.to]]
        return torch.cat(parts, -1).reshape(b, -1)


def main():
    spec = json.load(open(sys.argv[1]))
    torch.set_num_threads(spec["threads"])
    net = ConditionalUnet1D(**spec["unet"])
    weights = load_file(spec["weights"])
    enc_prefixes = ("obs_encoder.", "rgb_encoder.")
    # raises on any name/shape mismatch
    net.load_state_dict({k: v for k, v in weights.items() if not k.startswith(enc_prefixes)}, strict=True)
    net.eval()
    condition = Condition(spec).eval()
    missing, unexpected = condition.load_state_dict(
        {k: v for k, v in weights.items() if k.startswith(enc_prefixes)}, strict=False)
    if unexpected or [m for m in missing if not m.endswith("pos_grid")]:
        raise SystemExit(f"image encoder weights: missing {missing}, unexpected {unexpected}")
    h, a = spec["horizon"], spec["action_dim"]
    to, sd = spec["n_obs_steps"], spec["state_dim"]
    hw = (spec.get("image_encoder") or {}).get("image_size") or [1, 1]

    def inputs(b):
        return torch.randn(b, to, sd), torch.rand(b, to, 3, *hw), torch.randn(b, h, a)

    results = []
    with torch.no_grad():
        for c in spec["forward"]:
            b = c["batch"]
            obs, images, sample = inputs(b)
            t = torch.full((b,), 10, dtype=torch.long)

            def fwd():
                net(sample, t, global_cond=condition(obs, images))

            results.append(dict(case=c["case"], ms=median_ms(c["warmup"], c["iters"], fwd)))
        for c in spec.get("encode", []):
            obs, images, _ = inputs(c["batch"])
            results.append(dict(case=c["case"], ms=median_ms(c["warmup"], c["iters"], lambda: condition(obs, images))))
        for c in spec["chunks"]:
            sched = make_scheduler(c["scheduler"], c["noise"])
            obs, images, sample = inputs(1)

            def chunk():
                cond = condition(obs, images)
                sched.set_timesteps(c["n_d"])
                x = sample
                for t in sched.timesteps:
                    out = net(x, torch.full((1,), int(t), dtype=torch.long), global_cond=cond)
                    x = sched.step(out, t, x).prev_sample if HAVE_DIFFUSERS else sched.step(out, t, x)

            results.append(dict(case=c["case"], ms=median_ms(c["warmup"], c["iters"], chunk)))
    json.dump(dict(torch=torch.__version__, threads=torch.get_num_threads(),
                   schedulers="diffusers" if HAVE_DIFFUSERS else "plain torch arithmetic",
                   cases=results), sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
