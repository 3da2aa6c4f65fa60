"""Diffusion Policy's noise schedulers (``ddpm``, ``ddim``; diffusers'
formulas, their TOML options) on torch tensors::

    noise = vadf.noise.NoiseScheduler("ddpm", num_train_timesteps=100,
                                      beta_schedule="squaredcos_cap_v2")
    noisy = noise.add_noise(x0, eps, t)                      # training
    for k in noise.timesteps(n_denoise_steps):               # inference
        x = noise.step(model(x, k), k, x, n_denoise_steps, generator=g)
"""

from typing import List, Optional

import torch

from . import _native
from ._components import Component


class NoiseScheduler(Component):
    """Forward noising and reverse steps; every call takes the number of
    denoising steps, since HVTS changes it chunk by chunk."""

    _native_type = _native.NoiseScheduler
    _key = "noise"

    @property
    def num_train_timesteps(self) -> int:
        return self._n.num_train_timesteps

    @property
    def prediction_type(self) -> str:
        return self._n.prediction_type

    @property
    def needs_variance_noise(self) -> bool:
        """Whether ``step`` adds fresh noise (DDPM) or is deterministic (DDIM, η = 0)."""
        return self._n.needs_variance_noise

    @property
    def alphas_cumprod(self) -> torch.Tensor:
        return self._n.alphas_cumprod

    @property
    def betas(self) -> torch.Tensor:
        return self._n.betas

    def timesteps(self, n_denoise_steps: int) -> List[int]:
        """The descending timesteps of an ``n_denoise_steps`` reverse process."""
        return self._n.timesteps(n_denoise_steps)

    def add_noise(self, original: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """``sqrt(ᾱ_t) x₀ + sqrt(1-ᾱ_t) ε`` for per-sample ``timesteps`` ``[B]``."""
        return self._n.add_noise(original, noise, timesteps)

    def step(
        self,
        model_output: torch.Tensor,
        timestep: int,
        sample: torch.Tensor,
        n_denoise_steps: int,
        generator: Optional[torch.Generator] = None,
        variance_noise: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """One reverse step from ``timestep``. DDPM adds fresh noise: given as
        ``variance_noise`` or drawn here with ``generator``."""
        if variance_noise is None and self._n.needs_variance_noise:
            variance_noise = torch.randn(
                sample.shape, generator=generator, dtype=sample.dtype, device=sample.device
            )
        return self._n.step(model_output, int(timestep), sample, n_denoise_steps, variance_noise)
