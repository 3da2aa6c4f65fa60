"""A vadf policy from Python: a checkpoint ``vadf train`` wrote (or one
``vadf import dp`` / ``vadf import lerobot`` brought in), predicting action
chunks with any number of denoising steps::

    policy = vadf.Policy("runs/demo/train/checkpoints/last")
    out = policy.predict(history, n_denoise_steps=budget.n_denoise_steps,
                         n_action_steps=budget.n_action_steps)
    out["action"]        # the rows to execute; out["action_pred"]: the whole horizon
"""

from typing import Any, Dict, List, Optional, Sequence

import torch

from . import _native
from ._components import seed_from


class Policy:
    """A diffusion policy loaded from a checkpoint directory. ``weights``:
    ``"ema"`` (default; what Diffusion Policy evaluates) or ``"model"``.
    Dynamic plugin libraries the checkpoint's config names load only when
    listed in ``allow_plugins``."""

    def __init__(self, checkpoint: str, weights: str = "ema", seed: int = 0, allow_plugins: Sequence[str] = ()):
        self._n = _native.Policy(str(checkpoint), weights, int(seed), [str(p) for p in allow_plugins])

    @classmethod
    def load(cls, checkpoint: str, **kwargs: Any) -> "Policy":
        """``Policy(checkpoint, **kwargs)``."""
        return cls(checkpoint, **kwargs)

    @property
    def dims(self) -> Dict[str, Any]:
        """``state_dim``, ``action_dim``, ``horizon``, ``n_obs_steps``, ``n_action_steps``, ..."""
        return self._n.dims

    def predict(
        self,
        obs_history: List[Dict[str, Any]],
        n_denoise_steps: int,
        n_action_steps: Optional[int] = None,
        generator: Optional[torch.Generator] = None,
    ) -> Dict[str, torch.Tensor]:
        """One chunk from the recent observations, oldest first (each a dict
        with ``state`` and, for image policies, ``image`` uint8 ``[H, W, 3]``;
        a shorter history is padded with its first entry, as Diffusion
        Policy's env runner does). Returns ``action`` (the
        ``n_action_steps`` rows to execute, default the policy's) and
        ``action_pred`` (the whole horizon), float32, robot units."""
        hist = [
            {
                "state": torch.as_tensor(o["state"], dtype=torch.float32),
                **({"image": torch.as_tensor(o["image"], dtype=torch.uint8)} if o.get("image") is not None else {}),
            }
            for o in obs_history
        ]
        return self._n.predict(hist, int(n_denoise_steps), n_action_steps, seed_from(generator))
