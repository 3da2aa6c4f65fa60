"""HVTS in your control loop: a scheduler gives each action chunk its budget
(N_a executed steps, N_d denoising steps) from the current stage, recognised
online on the scheduler's own thread (``observe`` never waits for the
oracle, unless its table says ``blocking = true``)::

    sched = vadf.hvts.Scheduler.from_config("examples/configs/demo.toml")
    sched.reset(seed)
    sched.observe(step, obs["state"], obs.get("image"))
    budget = sched.plan(step)          # Budget(n_action_steps, n_denoise_steps, stage, note)

``plan_table`` plans a schedule table offline (``vadf hvts plan``).
"""

from typing import Any, Dict, NamedTuple, Optional, Sequence

import torch

from . import _native
from ._components import Component
from .data import Dataset


class Budget(NamedTuple):
    """The budget of one chunk."""

    n_action_steps: int
    n_denoise_steps: int
    stage: Optional[str] = None
    note: Optional[str] = None


class Scheduler(Component):
    """``fixed`` (vanilla DP: one budget) or ``hvts`` (the stage table +
    online stage tracking with its oracle: ``trajectory``, or ``vlm`` over
    openai / ollama). Built from keyword arguments it needs ``policy`` (the
    dims: ``horizon``, ``n_obs_steps``, ``n_action_steps``, ``state_dim``,
    ``action_dim``)."""

    _native_type = _native.Scheduler
    _key = "scheduler"
    _takes = ("run_seed", "policy")

    def reset(self, seed: int) -> None:
        """Starts an episode."""
        self._n.reset(int(seed))

    def observe(self, step: int, state, image=None) -> None:
        """Sees one control step: ``state`` (1-D, float), ``image`` (uint8
        ``[H, W, 3]``, numpy or torch) when the robot has a camera."""
        img = None if image is None else torch.as_tensor(image, dtype=torch.uint8)
        self._n.observe(int(step), torch.as_tensor(state, dtype=torch.float32), img)

    def plan(self, step: int) -> Budget:
        """The budget of the chunk starting at ``step``."""
        return Budget(*self._n.plan(int(step)))


def plan_table(
    config: Optional[str] = None,
    *,
    scheduler: Optional[Dict[str, Any]] = None,
    policy: Optional[Dict[str, Any]] = None,
    dataset: Optional[Dataset] = None,
    key: str = "scheduler",
    overrides: Sequence[str] = (),
    n_demos: int = 10,
    force: bool = False,
    root: Optional[str] = None,
) -> Dict[str, Any]:
    """Plans the schedule table of an ``hvts`` scheduler (its oracle
    decomposes the task and assigns budgets from ``n_demos`` demonstrations)
    and writes it to the scheduler's ``table`` file; without ``force`` an
    existing file is reused. Either ``config`` (a vadf TOML; its
    ``[dataset]`` gives the demos unless ``dataset`` does) or ``scheduler``
    (the table as a dict) with ``policy`` and ``dataset``. Returns the table."""
    kw: Dict[str, Any] = dict(key=key, n_demos=n_demos, force=force)
    if dataset is not None:
        kw["dataset"] = dataset._n
    if config is not None:
        return _native.plan_table(config=str(config), overrides=list(overrides), **kw)
    if scheduler is None or policy is None:
        raise TypeError("plan_table needs config=..., or scheduler={...} with policy={...} and dataset=...")
    return _native.plan_table(table=dict(scheduler), policy=dict(policy), root=root, **kw)
