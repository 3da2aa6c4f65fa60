"""The native sim as gymnasium environments, registered on ``import vadf``:
``gymnasium.make("vadf/PickPlace-v0")`` and ``"vadf/Push-v0"``. Options:
``obs_image=True`` adds the camera (the observation becomes a dict with
``state`` and ``image``), ``render_mode="rgb_array"`` returns that frame,
and any other key of the sim robot's table (``max_steps``, ``tolerance_scale``...).
``terminated`` is the task's success, ``truncated`` the sim's step limit."""

from typing import Any, Dict, Optional

import gymnasium
import numpy as np
from gymnasium import spaces

from .robot import Robot

IDS = {"vadf/PickPlace-v0": "pick-place", "vadf/Push-v0": "push"}


class SimEnv(gymnasium.Env):
    """A vadf sim task as a gymnasium environment."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "pick-place", obs_image: bool = False, render_mode: Optional[str] = None, **params: Any):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}; valid: None, 'rgb_array'")
        self.render_mode = render_mode
        self._image = obs_image
        self.robot = Robot("sim", task=task, obs_image=obs_image or render_mode == "rgb_array", **params)
        spec = self.robot.spec
        self.metadata = {**self.metadata, "render_fps": spec["control_hz"]}
        self.action_space = spaces.Box(
            np.asarray(spec["action_low"], dtype=np.float32), np.asarray(spec["action_high"], dtype=np.float32)
        )
        # Every sim state value is a position in the unit-square workspace, a
        # gripper closure in [0, 1] or a 0/1 flag (plugins/sim/README.md).
        state = spaces.Box(0.0, 1.0, (spec["state_dim"],), np.float32)
        if obs_image:
            h, w = spec["frame_size"]
            self.observation_space = spaces.Dict(
                {"state": state, "image": spaces.Box(0, 255, (h, w, 3), np.uint8)}
            )
        else:
            self.observation_space = state
        self._frame = None

    def _obs(self, o: Dict[str, Any]):
        state = o["state"].numpy()
        self._frame = o["image"].numpy() if "image" in o else None
        if self._image:
            return {"state": state, "image": self._frame}
        return state

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**63 - 1))
        return self._obs(self.robot.reset(episode_seed)), {}

    def step(self, action):
        obs, reward, done, success, stage = self.robot.act(np.asarray(action, dtype=np.float32))
        info = {"success": success, "true_stage": stage}
        return self._obs(obs), float(reward), bool(success), bool(done and not success), info

    def render(self):
        return None if self.render_mode is None else self._frame

    def close(self):
        self.robot.safe_stop()


def register() -> None:
    """Registers the sim tasks (idempotent)."""
    for env_id, task in IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point="vadf.envs:SimEnv", kwargs={"task": task})
