"""Demonstrations from any vadf dataset plugin (``sim-expert``, Diffusion
Policy's zarr ``zarr``, ``lerobot``) as torch tensors::

    demos = vadf.data.Dataset("sim-expert", task="pick-place", episodes=50).load()
    demos["state"], demos["action"], demos["episode_ends"]
"""

from typing import Dict

import torch

from . import _native
from ._components import Component


class Dataset(Component):
    """A source of demonstrations; loaded once, on first use."""

    _native_type = _native.Dataset
    _key = "dataset"
    _takes = ("run_seed",)

    def describe(self) -> str:
        """Where the data comes from."""
        return self._n.describe()

    def load(self) -> Dict[str, torch.Tensor]:
        """``state`` float32 ``[T, S]``, ``action`` float32 ``[T, A]``,
        ``episode_ends`` int64 ``[E]`` (exclusive, Diffusion Policy's
        ``meta/episode_ends``), and ``image`` uint8 ``[T, H, W, 3]`` when the
        data has frames."""
        return self._n.load()
