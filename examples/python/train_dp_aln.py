"""A plain PyTorch Diffusion-Policy-style training loop with VADF's ALN:
vadf.aln draws the timesteps and the trajectories, vadf.noise noises the
chunks, everything else (network, optimiser, data loader) is the user's.
Then a few evaluation episodes on the gymnasium sim with DDIM.

    python examples/python/train_dp_aln.py --steps 2000 --sampler aln
"""

import argparse

import gymnasium
import torch
import torch.nn as nn
import torch.nn.functional as F

import vadf
from vadf.aln import EpisodeSampler, EpisodeWindowSampler, TimestepSampler
from vadf.noise import NoiseScheduler

HORIZON, N_OBS, N_ACT = 16, 2, 8


class Windows(torch.utils.data.Dataset):
    """Every window of every episode: N_OBS states, HORIZON actions, in [-1, 1]."""

    def __init__(self, demos):
        self.state, self.action = demos["state"], demos["action"]
        self.s_lo, self.s_hi = self.state.min(0).values, self.state.max(0).values
        self.a_lo, self.a_hi = self.action.min(0).values, self.action.max(0).values
        ends = demos["episode_ends"].tolist()
        starts = [0] + ends[:-1]
        self.starts = [t for s, e in zip(starts, ends) for t in range(s, e - HORIZON + 1)]
        self.per_episode = [e - s - HORIZON + 1 for s, e in zip(starts, ends)]

    def norm_state(self, s):
        return 2 * (s - self.s_lo) / (self.s_hi - self.s_lo).clamp(min=1e-6) - 1

    def unnorm_action(self, a):
        return (a + 1) / 2 * (self.a_hi - self.a_lo).clamp(min=1e-6) + self.a_lo

    def __len__(self):
        return len(self.starts)

    def __getitem__(self, i):
        t = self.starts[i]
        obs = self.norm_state(self.state[t : t + N_OBS]).flatten()
        act = 2 * (self.action[t : t + HORIZON] - self.a_lo) / (self.a_hi - self.a_lo).clamp(min=1e-6) - 1
        return obs, act, i


class Denoiser(nn.Module):
    """ε-prediction MLP over the flattened chunk, conditioned on the observations and k."""

    def __init__(self, obs_dim, act_dim, k, width=256):
        super().__init__()
        self.embed = nn.Embedding(k, 64)
        self.net = nn.Sequential(
            nn.Linear(HORIZON * act_dim + obs_dim + 64, width), nn.Mish(),
            nn.Linear(width, width), nn.Mish(), nn.Linear(width, HORIZON * act_dim),
        )

    def forward(self, x, t, obs):
        h = torch.cat([x.flatten(1), obs, self.embed(t)], 1)
        return self.net(h).view_as(x)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--sampler", default="aln", help="uniform, importance, aln, min-snr, kim")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--save", default=None, help="where to torch.save the model and the samplers")
    args = ap.parse_args()
    torch.manual_seed(0)

    demos = vadf.data.Dataset("sim-expert", task="pick-place", episodes=args.episodes, recovery=0.3, tolerance_scale=2.0).load()
    data = Windows(demos)
    noise = NoiseScheduler("ddpm", num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    ts = TimestepSampler(args.sampler, num_train_timesteps=100, **({"warmup_steps": 100} if args.sampler == "aln" else {}))
    episodes = EpisodeSampler("aln-reweight")
    g = torch.Generator().manual_seed(0)
    window_sampler = EpisodeWindowSampler(episodes, data.per_episode, args.steps * args.batch_size, args.batch_size, g)
    loader = torch.utils.data.DataLoader(data, batch_size=args.batch_size, sampler=window_sampler)
    model = Denoiser(N_OBS * demos["state"].shape[1], demos["action"].shape[1], 100)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-6)

    for step, (obs, act, idx) in enumerate(loader):
        t = ts.sample(act.shape[0], generator=g)
        eps = torch.randn(act.shape, generator=g)
        pred = model(noise.add_noise(act, eps, t), t, obs)
        per_sample = F.mse_loss(pred, eps, reduction="none").mean(dim=(1, 2))
        loss = (per_sample * ts.loss_weights(t)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        ts.update(t, per_sample.detach(), step, args.steps)
        episodes.update(window_sampler.episode_of(idx), t, per_sample.detach(), step, args.steps)
        if step % max(1, args.steps // 10) == 0:
            p = ts.probs()
            entropy = float(-(p * p.clamp(min=1e-12).log()).sum())
            print(f"step {step:5d}  loss {loss.item():.4f}  π entropy {entropy:.3f}")

    if args.save:
        torch.save({"model": model.state_dict(), "timesteps": ts.state_dict(), "episodes": episodes.state_dict()}, args.save)

    # evaluation: DDIM-10 chunks, N_ACT executed, on the gymnasium sim
    ddim = NoiseScheduler("ddim", num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    env = gymnasium.make("vadf/PickPlace-v0", tolerance_scale=2.0)
    wins = 0
    for ep in range(args.eval_episodes):
        s, _ = env.reset(seed=100_000 + ep)
        history = [torch.as_tensor(s)] * N_OBS
        done = success = False
        while not done:
            obs = data.norm_state(torch.stack(history[-N_OBS:])).flatten()[None]
            x = torch.randn(1, HORIZON, demos["action"].shape[1], generator=g)
            with torch.no_grad():
                for k in ddim.timesteps(10):
                    x = ddim.step(model(x, torch.tensor([k]), obs), k, x, 10)
            for a in data.unnorm_action(x[0, N_OBS - 1 : N_OBS - 1 + N_ACT]):
                s, _, success, truncated, _ = env.step(a.numpy())
                history.append(torch.as_tensor(s))
                done = success or truncated
                if done:
                    break
        wins += bool(success)
    print(f"success {wins}/{args.eval_episodes} with the {args.sampler} sampler after {args.steps} steps")


if __name__ == "__main__":
    main()
