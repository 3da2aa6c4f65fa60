"""vadf.hvts: schedulers and table planning, in a Python control loop on the sim."""

import pytest
import torch
from conftest import CONFIGS

import vadf
from vadf.hvts import Budget, Scheduler, plan_table

DEMO = str(CONFIGS / "demo.toml")
POLICY = dict(state_dim=8, action_dim=3, horizon=16, n_obs_steps=2, n_action_steps=8)


def test_fixed_gives_its_budget_every_chunk():
    s = Scheduler("fixed", n_action_steps=6, n_denoise_steps=12, policy=POLICY)
    s.reset(0)
    s.observe(0, torch.zeros(8))
    assert s.plan(0)[:2] == (6, 12) and isinstance(s.plan(6), Budget)
    with pytest.raises(vadf.ConfigError, match="n_action_steps"):
        Scheduler("fixed", n_action_steps=40, n_denoise_steps=12, policy=POLICY)
    with pytest.raises(vadf.InvalidError, match="policy"):
        Scheduler("fixed", n_action_steps=6, n_denoise_steps=12)


def test_hvts_plans_a_table_and_schedules_a_sim_episode_by_stage(tmp_path):
    table_file = tmp_path / "schedule.toml"
    overrides = [f'scheduler.table="{table_file}"', "dataset.episodes=6"]
    table = plan_table(DEMO, overrides=overrides, n_demos=6)
    assert table_file.is_file() and len(table["stages"]) == 5
    lo_a, hi_a = table["ranges"]["n_action_steps"]
    lo_d, hi_d = table["ranges"]["n_denoise_steps"]
    names = [st["name"] for st in table["stages"]]

    sched = Scheduler.from_config(DEMO, overrides=overrides)
    robot = vadf.Robot.from_config(DEMO)
    sched.reset(7)
    obs = robot.reset(7)
    sched.observe(0, obs["state"])
    seen, step, done = [], 0, False
    while step < 120 and not done:
        b = sched.plan(step)
        assert lo_a <= b.n_action_steps <= hi_a and lo_d <= b.n_denoise_steps <= hi_d
        assert b.stage in names
        seen.append(b.stage)
        for _ in range(b.n_action_steps):
            obs, _, done, _, _ = robot.act(reach_then_carry(obs["state"]))
            step += 1
            sched.observe(step, obs["state"])
            if done:
                break
    assert seen[0] == names[0] and len(set(seen)) >= 2, seen
    robot.safe_stop()


def reach_then_carry(s: torch.Tensor) -> torch.Tensor:
    """A crude scripted action on the pick-place state (gripper xy, closure,
    holding, object xy, zone xy): to the object, close on it, head for the zone."""
    holding = bool(s[3] >= 0.5)
    near = bool((s[:2] - s[4:6]).norm() < 0.02)
    target = s[6:8] if holding else s[4:6]
    return torch.cat([target, torch.tensor([1.0 if holding or near else 0.0])])


def test_planning_without_demos_is_refused():
    with pytest.raises(vadf.InvalidError, match="demonstrations"):
        plan_table(scheduler={"kind": "hvts", "table": "x.toml", "task": "t", "oracle": {"kind": "trajectory"}}, policy=POLICY)
