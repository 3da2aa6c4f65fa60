"""LeRobot's DiffusionPolicy (the PyPI `lerobot`, 0.4.4) trained with its
timestep draw replaced by VADF's ALN, through hooks on the policy object
(vadf.lerobot.AlnHooks: no fork, no patch of LeRobot's code), on the sim's
pick-place demos (state-only: the gripper as `observation.state`, the object
and the zone as `observation.environment_state`).

    PYTHONPATH=$(bash scripts/reference-py.sh) python examples/python/lerobot_aln.py --steps 300

LeRobot 0.4.4 pins torch < 2.11; scripts/reference-py.sh installs it
without its pins next to the project's torch 2.13 (the part used here, the
diffusion policy, runs there: python/tests/test_lerobot.py checks it).
"""

import argparse

import torch

import vadf
from vadf.aln import TimestepSampler
from vadf.lerobot import AlnHooks, import_diffusion_policy

DiffusionConfig, DiffusionPolicy, FeatureType, PolicyFeature = import_diffusion_policy()

N_OBS, HORIZON = 2, 16


def windows(demos, batch_size, g):
    """A random batch of LeRobot-style windows, min-max normalised to [-1, 1]
    (LeRobot 0.4 normalises in its processors, outside the policy)."""
    s, a = demos["state"], demos["action"]
    norm = lambda x: 2 * (x - x.min(0).values) / (x.max(0).values - x.min(0).values).clamp(min=1e-6) - 1  # noqa: E731
    s, a = norm(s), norm(a)
    ends = demos["episode_ends"].tolist()
    starts = [0] + ends[:-1]
    valid = torch.tensor([t for b, e in zip(starts, ends) for t in range(b, e - HORIZON + 1)])
    while True:
        t0 = valid[torch.randint(len(valid), (batch_size,), generator=g)]
        obs = torch.stack([s[t : t + N_OBS] for t in t0.tolist()])
        act = torch.stack([a[t : t + HORIZON] for t in t0.tolist()])
        yield {
            "observation.state": obs[..., :4],
            "observation.environment_state": obs[..., 4:],
            "action": act,
            "action_is_pad": torch.zeros(batch_size, HORIZON, dtype=torch.bool),
        }


def build_policy():
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(4,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(3,))},
        n_obs_steps=N_OBS, horizon=HORIZON, n_action_steps=8,
        down_dims=(32, 64, 128), diffusion_step_embed_dim=32, device="cpu",
    )
    return DiffusionPolicy(cfg)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--sampler", default="aln")
    ap.add_argument("--entropy-coef", type=float, default=None, help="aln's λ (default: its table's, the paper's 10)")
    ap.add_argument("--warmup-steps", type=int, default=None, help="aln's uniform warm-up (default: its table's)")
    args = ap.parse_args()
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    demos = vadf.data.Dataset("sim-expert", task="pick-place", episodes=50, tolerance_scale=2.0).load()
    policy = build_policy()
    options = {"entropy_coef": args.entropy_coef, "warmup_steps": args.warmup_steps}
    sampler = TimestepSampler(
        args.sampler,
        num_train_timesteps=policy.config.num_train_timesteps,
        **{k: v for k, v in options.items() if v is not None},
    )
    entropy = lambda p: float(-(p * p.clamp(min=1e-12).log()).sum())  # noqa: E731
    losses, h0 = [], entropy(sampler.probs())
    hooks = AlnHooks(policy, sampler, generator=g)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for step, batch in zip(range(args.steps), windows(demos, args.batch_size, g)):
        loss, per_sample, t = hooks.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sampler.update(t, per_sample, step, args.steps)
        losses.append(loss.item())
        if step % max(1, args.steps // 10) == 0 or step == args.steps - 1:
            print(f"step {step:4d}  loss {loss.item():.4f}  π entropy {entropy(sampler.probs()):.3f}")
    hooks.remove()
    n = max(1, len(losses) // 5)
    first, last = sum(losses[:n]) / n, sum(losses[-n:]) / n
    print(f"loss: first {n} steps {first:.4f}, last {n} steps {last:.4f}; "
          f"π entropy {h0:.3f} -> {entropy(sampler.probs()):.3f} (uniform: log K)")
    # the trained policy, unhooked, predicts as LeRobot does
    policy.eval()
    batch = next(windows(demos, 1, g))
    with torch.no_grad():
        action = policy.select_action({k: v[:, -1] for k, v in batch.items() if k.startswith("observation")})
    print(f"select_action -> {tuple(action.shape)}")


if __name__ == "__main__":
    main()
