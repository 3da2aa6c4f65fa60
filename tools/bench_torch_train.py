#!/usr/bin/env python3
"""PyTorch-eager side of `vadf bench train`: Diffusion Policy's training step.

`vadf bench train CONFIG` writes the network's initial weights (DP
state_dict names), the demonstrations it trains on and a JSON spec, runs

    python3 tools/bench_torch_train.py SPEC.json

and reads one JSON object from stdout. This script builds the same network
from tools/dp_reference.py (the transcription of DP's ConditionalUnet1D),
loads those weights strictly, sets torch's intra-op threads to the spec's
(tch's) and runs DP's training step (`TrainDiffusionUnetLowdimWorkspace`
with `DiffusionUnetLowdimPolicy.compute_loss`, obs_as_global_cond):

- data: DP's `SequenceSampler` windows (horizon, pad_before = n_obs_steps - 1,
  pad_after = n_action_steps - 1, edge rows repeated) drawn uniformly,
  gathered from the in-memory arrays and normalised by DP's
  `LinearNormalizer` in `limits` mode (to [-1, 1]), in the step as a
  DataLoader with num_workers = 0 would;
- loss: uniform timesteps, DDPM `add_noise`, the U-Net on the noisy actions
  with the flattened first n_obs_steps observations as global condition,
  MSE to the noise (epsilon prediction) or to the actions (sample);
- update: backward, clip_grad_norm_ when the spec has grad_clip,
  `torch.optim.AdamW`, zero_grad, the cosine LR schedule with warm-up
  (diffusers' get_scheduler("cosine")), DP's `EMAModel.step` when enabled.

`warmup` untimed steps, then `steps` timed ones (time.perf_counter);
reports the median and mean step time, the first and last timed loss and
the peak RSS of this process (getrusage).
"""
import json
import math
import os
import resource
import sys
import time

import numpy as np
import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dp_reference import ConditionalUnet1D  # noqa: E402


def windows(ends, horizon, pad_before, pad_after):
    """DP's create_indices: (first row, episode start, episode end) per window."""
    out, start = [], 0
    for end in ends:
        length = end - start
        for i in range(-pad_before, length - horizon + pad_after + 1):
            out.append((start + i, start, end))
        start = end
    return np.array(out, dtype=np.int64)


def limits(x):
    """DP's LinearNormalizer, mode limits, output [-1, 1] (range_eps 1e-4)."""
    lo, hi = x.min(0), x.max(0)
    rng = hi - lo
    small = rng < 1e-4
    rng[small] = 2.0
    scale = 2.0 / rng
    offset = -1.0 - scale * lo
    offset[small] = -lo[small] * scale[small]  # constant dims map to 0 (DP: (0 - min) * 1)
    return scale.astype(np.float32), offset.astype(np.float32)


def alphas_cumprod(cfg):
    k = cfg.get("num_train_timesteps", 100)
    if cfg.get("beta_schedule", "squaredcos_cap_v2") == "linear":
        betas = torch.linspace(cfg.get("beta_start", 1e-4), cfg.get("beta_end", 0.02), k)
    else:
        f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
        betas = torch.tensor([min(1 - f((i + 1) / k) / f(i / k), 0.999) for i in range(k)],
                             dtype=torch.float32)
    return torch.cumprod(1.0 - betas, dim=0)


class Ema:
    """DP's EMAModel (power warm-up, inv_gamma, min/max decay)."""

    def __init__(self, model, cfg):
        self.cfg, self.step_n = cfg, 0
        self.params = [p.detach().clone() for p in model.parameters()]

    def decay(self):
        c = self.cfg
        step = max(0, self.step_n - c.get("update_after_step", 0) - 1)
        if step <= 0:
            return 0.0
        value = 1 - (1 + step / c.get("inv_gamma", 1.0)) ** -c.get("power", 0.75)
        return max(c.get("min_value", 0.0), min(value, c.get("max_value", 0.9999)))

    @torch.no_grad()
    def step(self, model):
        d = self.decay()
        for e, p in zip(self.params, model.parameters()):
            e.mul_(d)
            e.add_(p.data, alpha=1 - d)
        self.step_n += 1


def main():
    spec = json.load(open(sys.argv[1]))
    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    net = ConditionalUnet1D(**spec["unet"])
    net.load_state_dict(load_file(spec["weights"]), strict=True)
    net.train()
    data = load_file(spec["data"])
    state, action = data["state"].numpy(), data["action"].numpy()
    if spec.get("state_indices") is not None:
        state = state[:, spec["state_indices"]]
    ends = data["episode_ends"].tolist()
    h, to, na = spec["horizon"], spec["n_obs_steps"], spec["n_action_steps"]
    wins = windows(ends, h, to - 1, na - 1)
    s_scale, s_off = limits(state)
    a_scale, a_off = limits(action)
    ac = alphas_cumprod(spec["noise"])
    k = len(ac)
    epsilon = spec["noise"].get("prediction_type", "epsilon") == "epsilon"
    o = spec["optim"]
    opt = torch.optim.AdamW(net.parameters(), lr=o["lr"], betas=tuple(o["betas"]), eps=o["eps"],
                            weight_decay=o["weight_decay"])
    total, warm = spec["lr_schedule"]["total_steps"], spec["lr_schedule"]["warmup_steps"]

    def lr_lambda(step):  # diffusers' cosine schedule with warm-up
        if step < warm:
            return step / max(1, warm)
        p = (step - warm) / max(1, total - warm)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * p)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda)
    ema = Ema(net, spec["ema"]) if spec["ema"]["enabled"] else None
    rng = np.random.default_rng(0)
    b = spec["batch"]
    offsets = np.arange(h)

    def step():
        w = wins[rng.integers(0, len(wins), b)]
        rows = np.clip(w[:, :1] + offsets, w[:, 1:2], w[:, 2:3] - 1)
        obs = torch.from_numpy(state[rows[:, :to]] * s_scale + s_off)
        act = torch.from_numpy(action[rows] * a_scale + a_off)
        noise = torch.randn(act.shape)
        t = torch.randint(0, k, (b,))
        a_t = ac[t].view(-1, 1, 1)
        noisy = a_t.sqrt() * act + (1 - a_t).sqrt() * noise
        pred = net(noisy, t, global_cond=obs.reshape(b, -1))
        loss = torch.nn.functional.mse_loss(pred, noise if epsilon else act)
        loss.backward()
        if spec.get("grad_clip") is not None:
            torch.nn.utils.clip_grad_norm_(net.parameters(), spec["grad_clip"])
        opt.step()
        opt.zero_grad()
        sched.step()
        if ema is not None:
            ema.step(net)
        return loss.item()

    for _ in range(spec["warmup"]):
        step()
    times, losses = [], []
    for _ in range(max(1, spec["steps"])):
        t0 = time.perf_counter()
        losses.append(step())
        times.append((time.perf_counter() - t0) * 1e3)
    ordered = sorted(times)
    print(json.dumps({
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "step_ms": ordered[len(ordered) // 2],
        "mean_ms": sum(times) / len(times),
        "loss_first": losses[0],
        "loss_last": losses[-1],
        "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }))


if __name__ == "__main__":
    main()
