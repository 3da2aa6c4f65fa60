"""Any vadf robot from Python (the native sim, the gym bridge, the ARX5 arm),
step by step; safe-stopped on ``safe_stop()``, on leaving a ``with`` block
and when the object is collected::

    with vadf.Robot("sim", task="pick-place", obs_image=True) as robot:
        obs = robot.reset(seed=0)
        obs, reward, done, success, stage = robot.act(action)
"""

from typing import Any, Dict, Optional, Tuple

import torch

from . import _native
from ._components import Component


class Robot(Component):
    """A robot or simulator (its table's keys as keyword arguments)."""

    _native_type = _native.Robot
    _key = "robot"
    _takes = ("run_seed",)

    @property
    def spec(self) -> Dict[str, Any]:
        """``name``, ``state_dim``, ``action_dim``, ``control_hz``,
        ``action_low``, ``action_high``, ``max_steps``, ``frame_size``, ``physical``."""
        return self._n.spec

    def reset(self, seed: int = 0) -> Dict[str, torch.Tensor]:
        """Starts an episode: the observation (``state`` float32, and
        ``image`` uint8 ``[H, W, 3]`` / ``points`` float32 ``[P, 3]`` when configured)."""
        return self._n.reset(int(seed))

    def act(self, action) -> Tuple[Dict[str, torch.Tensor], float, bool, bool, Optional[int]]:
        """Applies one action (robot units): ``(observation, reward, done,
        success, true_stage)``."""
        return self._n.act(torch.as_tensor(action, dtype=torch.float32))

    def safe_stop(self) -> None:
        """Brings the robot to a safe, non-moving state."""
        self._n.safe_stop()

    def __enter__(self) -> "Robot":
        return self

    def __exit__(self, *exc) -> None:
        self.safe_stop()
