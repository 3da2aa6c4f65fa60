"""Learnability check of a vadf-sim task: trains a small Diffusion Policy
(ConditionalUnet1D, as in real-stanford/diffusion_policy, low-dim state,
horizon 16, n_obs_steps 2, n_action_steps 8) on the scripted expert's demos
and rolls it out in the simulator, reporting the success rate.

The simulator runs as a subprocess (`cargo run -p vadf-sim --example sim_pipe`
builds it). Only torch, numpy and diffusers (already in the project venv).

    python plugins/sim/tools/learnability.py --sim $CARGO_TARGET_DIR/debug/examples/sim_pipe \
        --task pick-place --episodes 100 --steps 3000
"""
import argparse
import math
import subprocess
import time

import numpy as np
import torch
import torch.nn as nn
from diffusers import DDIMScheduler, DDPMScheduler


# ---------------------------------------------------------------- the network
class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        half = self.dim // 2
        f = torch.exp(torch.arange(half, device=x.device) * -(math.log(10000) / (half - 1)))
        e = x.float()[:, None] * f[None, :]
        return torch.cat((e.sin(), e.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, groups=8):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ResBlock(nn.Module):
    def __init__(self, cin, cout, cond_dim, k, groups):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, k, groups), Conv1dBlock(cout, cout, k, groups)])
        self.cout = cout
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.res = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, c):
        out = self.blocks[0](x)
        e = self.cond(c).reshape(x.shape[0], 2, self.cout, 1)
        out = e[:, 0] * out + e[:, 1]
        return self.blocks[1](out) + self.res(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim, global_cond_dim, dsed, down_dims, k=5, groups=8):
        super().__init__()
        dims = [input_dim] + list(down_dims)
        self.step = nn.Sequential(SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed))
        cd = dsed + global_cond_dim
        io = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(io):
            last = i >= len(io) - 1
            self.down.append(nn.ModuleList([ResBlock(a, b, cd, k, groups), ResBlock(b, b, cd, k, groups),
                                            nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity()]))
        m = dims[-1]
        self.mid = nn.ModuleList([ResBlock(m, m, cd, k, groups), ResBlock(m, m, cd, k, groups)])
        self.up = nn.ModuleList()
        for i, (a, b) in enumerate(reversed(io[1:])):
            last = i >= len(io) - 1
            self.up.append(nn.ModuleList([ResBlock(2 * b, a, cd, k, groups), ResBlock(a, a, cd, k, groups),
                                          nn.ConvTranspose1d(a, a, 4, 2, 1) if not last else nn.Identity()]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], k, groups), nn.Conv1d(down_dims[0], input_dim, 1))

    def forward(self, x, t, cond):
        x = x.moveaxis(-1, -2)
        c = torch.cat([self.step(t), cond], dim=-1)
        h = []
        for r1, r2, d in self.down:
            x = r2(r1(x, c), c)
            h.append(x)
            x = d(x)
        for r in self.mid:
            x = r(x, c)
        for r1, r2, u in self.up:
            x = torch.cat((x, h.pop()), dim=1)
            x = u(r2(r1(x, c), c))
        return self.final(x).moveaxis(-1, -2)


# ------------------------------------------------------------- the simulator
class Sim:
    def __init__(self, exe, task, max_steps):
        self.p = subprocess.Popen([exe], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        assert self.cmd(f"task {task} {max_steps}") == "OK"

    def cmd(self, line):
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        r = self.p.stdout.readline().strip()
        if r.startswith("ERR"):
            raise RuntimeError(r)
        return r

    def demos(self, n, seed, recovery=0.0):
        head = self.cmd(f"demos {n} {seed} {recovery}")
        steps = int(head.split()[1])
        S, A = [], []
        for _ in range(steps):
            s, a = self.p.stdout.readline().split("|")
            S.append([float(v) for v in s.split()])
            A.append([float(v) for v in a.split()])
        ends = [int(v) for v in self.p.stdout.readline().split()[1:]]
        return np.array(S, np.float32), np.array(A, np.float32), ends

    def reset(self, seed):
        return np.array(self.cmd(f"reset {seed}").split()[1:], np.float32)

    def step(self, a):
        s, rest = self.cmd("step " + " ".join(f"{v:.6f}" for v in a))[2:].split("|")
        r, done, ok, stage = rest.split()
        return np.array(s.split(), np.float32), float(r), done == "1", ok == "1", int(stage)


def limits(x):
    lo, hi = x.min(0), x.max(0)
    rng = hi - lo
    scale = np.where(rng < 1e-4, 1.0, 2.0 / np.maximum(rng, 1e-12))
    offset = np.where(rng < 1e-4, -lo, -1.0 - scale * lo)
    return scale.astype(np.float32), offset.astype(np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim", required=True)
    ap.add_argument("--task", default="pick-place")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--down", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--dsed", type=int, default=64)
    ap.add_argument("--eval", type=int, default=50)
    ap.add_argument("--ddim", type=int, default=16)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--recovery", type=float, default=0.0, help="fraction of demos showing a missed grasp and its recovery")
    ap.add_argument("--save", help="write the trained EMA model here")
    ap.add_argument("--load", help="skip training, load an EMA model written by --save")
    ap.add_argument("--trace", action="store_true", help="print the state every chunk of the first rollout")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    H, O, NA = 16, 2, 8
    sim = Sim(args.sim, args.task, args.max_steps)
    S, A, ends = sim.demos(args.episodes, 0, args.recovery)
    ss, so = limits(S)
    as_, ao = limits(A)
    Sn, An = S * ss + so, A * as_ + ao
    # DP's SequenceSampler windows: pad_before O-1, pad_after NA-1, edges repeated.
    idx = []
    start = 0
    for e in ends:
        L = e - start
        for w in range(-(O - 1), L - H + (NA - 1) + 1):
            idx.append([start + min(max(w + i, 0), L - 1) for i in range(H)])
        start = e
    idx = np.array(idx)
    sd, ad = S.shape[1], A.shape[1]
    net = ConditionalUnet1D(ad, sd * O, args.dsed, args.down)
    ema = ConditionalUnet1D(ad, sd * O, args.dsed, args.down)
    ema.load_state_dict(net.state_dict())
    n_params = sum(p.numel() for p in net.parameters())
    sched = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          prediction_type="epsilon", variance_type="fixed_small")
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, betas=(0.95, 0.999), weight_decay=1e-6)
    warm = min(500, args.steps // 10)
    lr_at = lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(s, args.steps) / args.steps))
    lrs = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    Sn_t, An_t = torch.from_numpy(Sn), torch.from_numpy(An)
    print(f"{args.task}: {len(ends)} demos, {len(S)} steps, {len(idx)} windows, {n_params} parameters", flush=True)
    t0 = time.time()
    if args.load:
        ema.load_state_dict(torch.load(args.load))
        args.steps = 0
    for step in range(args.steps):
        b = torch.from_numpy(idx[rng.integers(0, len(idx), args.batch)])
        obs = Sn_t[b[:, :O]].reshape(args.batch, -1)
        act = An_t[b]
        noise = torch.randn_like(act)
        t = torch.randint(0, 100, (args.batch,))
        loss = nn.functional.mse_loss(net(sched.add_noise(act, noise, t), t, obs), noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
        lrs.step()
        decay = min(0.9999, max(0.0, 1 - (1 + step) ** -0.75))
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), net.parameters()):
                pe.mul_(decay).add_(p, alpha=1 - decay)
            for be, bb in zip(ema.buffers(), net.buffers()):
                be.copy_(bb)
        if step % 500 == 0 or step == args.steps - 1:
            print(f"step {step} loss {loss.item():.4f} {time.time() - t0:.0f}s", flush=True)
    train_s = time.time() - t0
    if args.save:
        torch.save(ema.state_dict(), args.save)
    ddim = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                         prediction_type="epsilon", set_alpha_to_one=True, steps_offset=0)
    ddim.set_timesteps(args.ddim)
    ema.eval()
    wins, t1 = 0, time.time()
    stage_hist = np.zeros(8, int)
    for k in range(args.eval):
        seed = 100000 + k
        s = sim.reset(seed)
        hist = [s, s]
        done, ok, stage = False, False, 0
        max_stage, n = 0, 0
        while not done:
            if args.trace and k == 0:
                print("  t", n, "state", np.round(hist[-1], 3).tolist(), "stage", stage, flush=True)
            cond = torch.from_numpy((np.stack(hist[-O:]) * ss + so).reshape(1, -1))
            x = torch.randn(1, H, ad)
            with torch.no_grad():
                for t in ddim.timesteps:
                    x = ddim.step(ema(x, t.reshape(1), cond), t, x).prev_sample
            acts = (x[0].numpy() - ao) / as_
            for a in acts[O - 1:O - 1 + NA]:
                s, r, done, ok, stage = sim.step(np.clip(a, 0.0, 1.0))
                hist.append(s)
                max_stage, n = max(max_stage, stage), n + 1
                if done:
                    break
        wins += ok
        stage_hist[stage] += 1
        print(f"eval seed {seed}: {'success' if ok else 'fail'} (last stage {stage}, furthest stage {max_stage}, {n} steps)", flush=True)
    print(f"RESULT task={args.task} demos={len(ends)} recovery={args.recovery} steps={args.steps} batch={args.batch} lr={args.lr} "
          f"down={args.down} params={n_params} train_s={train_s:.0f} eval_s={time.time() - t1:.0f} "
          f"success={wins}/{args.eval} last_stage_hist={stage_hist.tolist()}", flush=True)


if __name__ == "__main__":
    main()
