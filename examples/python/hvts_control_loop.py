"""A Python control loop with VADF's HVTS on the gymnasium sim: a vadf
policy (a checkpoint `vadf train` wrote) predicts each chunk with the budget
the HVTS scheduler gives it for the current stage, and the fixed schedule of
vanilla Diffusion Policy runs on the same seeds for comparison.

    vadf train examples/configs/demo.toml --run-dir runs/demo/train
    python examples/python/hvts_control_loop.py --checkpoint runs/demo/train/checkpoints/last
"""

import argparse
import time
from pathlib import Path

import gymnasium
import torch

import vadf
from vadf.hvts import Budget, Scheduler, plan_table

DEMO = Path(__file__).resolve().parents[1] / "configs" / "demo.toml"


def episode(env, policy, sched, seed, g):
    """One episode; returns (success, chunks, denoising steps, seconds in predict)."""
    obs, _ = env.reset(seed=seed)
    sched.reset(seed)
    history = [{"state": torch.as_tensor(obs)}]
    sched.observe(0, obs)
    step, chunks, nfe, busy = 0, 0, 0, 0.0
    while True:
        b: Budget = sched.plan(step)
        t0 = time.perf_counter()
        out = policy.predict(history, b.n_denoise_steps, b.n_action_steps, generator=g)
        busy += time.perf_counter() - t0
        chunks, nfe = chunks + 1, nfe + b.n_denoise_steps
        for a in out["action"]:
            obs, _, success, truncated, _ = env.step(a.numpy())
            step += 1
            history = (history + [{"state": torch.as_tensor(obs)}])[-policy.dims["n_obs_steps"]:]
            sched.observe(step, obs)
            if success or truncated:
                return success, chunks, nfe, busy


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--table", default="schedule.toml", help="where the planned schedule table goes")
    args = ap.parse_args()
    torch.set_num_threads(1)
    table = Path(args.table).resolve()
    overrides = [f'scheduler.table="{table}"']
    plan_table(str(DEMO), overrides=overrides)  # planned once, reused after
    policy = vadf.Policy(args.checkpoint)
    env = gymnasium.make("vadf/PickPlace-v0", max_steps=300, tolerance_scale=2.0)
    schedulers = {
        "DDPM + HVTS": Scheduler.from_config(str(DEMO), overrides=overrides),
        "DDPM-50 fixed": Scheduler("fixed", n_action_steps=8, n_denoise_steps=50, policy=policy.dims),
    }
    for label, sched in schedulers.items():
        g = torch.Generator().manual_seed(0)
        runs = [episode(env, policy, sched, 100_000 + i, g) for i in range(args.episodes)]
        wins = sum(r[0] for r in runs)
        chunks = sum(r[1] for r in runs)
        print(
            f"{label:14s} success {wins}/{len(runs)}  mean N_d {sum(r[2] for r in runs) / chunks:.1f}  "
            f"chunks/episode {chunks / len(runs):.1f}  predict {1000 * sum(r[3] for r in runs) / chunks:.1f} ms/chunk"
        )


if __name__ == "__main__":
    main()
