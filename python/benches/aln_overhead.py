"""What `vadf.aln` adds to a PyTorch training step: the sampler's
sample + update per step, as a ratio to the step it is attached to (Diffusion
Policy's ConditionalUnet1D, tools/dp_reference.py: forward, backward, AdamW),
timed side by side in one run, rounds interleaved.

    .venv/bin/python python/benches/aln_overhead.py --batch 256 --rounds 7

Each round times one plain step (torch.randint timesteps, DP's draw) and one
ALN step (vadf.aln sample, the same step, vadf.aln update). The overhead is
the sampler's time / the plain step's; its interval is the range over
rounds of that ratio. The verdict: met when the upper end is within the
target (2%)."""

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

import vadf

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
from dp_reference import ConditionalUnet1D  # noqa: E402

NETS = {
    # the demo's CPU-sized U-Net and DP-C Push-T's (65.8M parameters)
    "demo": dict(label="demo U-Net [32, 64, 128]", down_dims=[32, 64, 128], diffusion_step_embed_dim=32, kernel_size=5, state=8, action=3),
    "dpc-pusht": dict(label="DP-C Push-T [512, 1024, 2048]", down_dims=[512, 1024, 2048], diffusion_step_embed_dim=128, kernel_size=5, state=20, action=2),
}


def verdict(ratios, target):
    """'met' when every round's overhead ratio is within `target`."""
    return "met" if max(ratios) <= target else "not met"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--nets", default=",".join(NETS), help="comma-separated: " + ", ".join(NETS))
    ap.add_argument("--target", type=float, default=0.02)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"batch {args.batch}, K {args.k}, {args.threads} threads, {args.rounds} rounds, torch {torch.__version__}")
    print("| step | plain step (median) | vadf.aln sample+update (median) | overhead (min–max over rounds) | verdict (≤ 2%) |")
    print("|---|---:|---:|---:|---|")
    for name in args.nets.split(","):
        c = NETS[name]
        torch.manual_seed(0)
        net = ConditionalUnet1D(c["action"], global_cond_dim=2 * c["state"], down_dims=c["down_dims"],
                                diffusion_step_embed_dim=c["diffusion_step_embed_dim"], kernel_size=c["kernel_size"],
                                cond_predict_scale=True)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
        noise = vadf.noise.NoiseScheduler("ddpm", num_train_timesteps=args.k)
        sampler = vadf.aln.TimestepSampler("aln", num_train_timesteps=args.k, warmup_steps=0)
        x0 = torch.randn(args.batch, 16, c["action"])
        cond = torch.randn(args.batch, 2 * c["state"])
        g = torch.Generator().manual_seed(0)

        def step(t):
            eps = torch.randn(x0.shape, generator=g)
            pred = net(noise.add_noise(x0, eps, t), t, global_cond=cond)
            per_sample = F.mse_loss(pred, eps, reduction="none").mean(dim=(1, 2))
            opt.zero_grad()
            per_sample.mean().backward()
            opt.step()
            return per_sample.detach()

        step(torch.randint(0, args.k, (args.batch,), generator=g))  # warm-up
        plain, alns, ratios = [], [], []
        for r in range(args.rounds + 1):
            t0 = time.perf_counter()
            step(torch.randint(0, args.k, (args.batch,), generator=g))
            p = time.perf_counter() - t0
            t0 = time.perf_counter()
            t = sampler.sample(args.batch, generator=g)
            s1 = time.perf_counter() - t0
            losses = step(t)
            t0 = time.perf_counter()
            sampler.update(t, losses, r, args.rounds + 1)
            s = s1 + time.perf_counter() - t0
            if r == 0:
                continue  # the sampler's first update builds its graph
            plain.append(p)
            alns.append(s)
            ratios.append(s / p)
        print(f"| {c['label']} | {1000 * statistics.median(plain):.1f} ms | {1000 * statistics.median(alns):.2f} ms | "
              f"{100 * statistics.median(ratios):.2f}% ({100 * min(ratios):.2f}–{100 * max(ratios):.2f}%) | "
              f"{verdict(ratios, args.target)} |")
        assert all(math.isfinite(x) for x in ratios)


if __name__ == "__main__":
    main()
