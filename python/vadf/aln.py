"""ALN in your training loop: the learned timestep sampler π (REINFORCE with
entropy), the baselines beside it (``uniform``, ``importance``, ``min-snr``,
``kim``) and the trajectory re-weighting (``aln-reweight``), with the options
and defaults of their vadf TOML tables (plugins/aln/README.md)::

    sampler = vadf.aln.TimestepSampler("aln", num_train_timesteps=100)
    t = sampler.sample(batch_size, generator=g, device=x.device)
    loss = (F.mse_loss(pred, noise, reduction="none").mean(dim=(1, 2)))
    (loss * sampler.loss_weights(t).to(loss)).mean().backward()
    sampler.update(t, loss.detach(), step, total_steps)

``state_dict()`` / ``load_state_dict()`` checkpoint a sampler with the model.
"""

from typing import Iterator, Optional, Sequence

import torch

from . import _native
from ._components import Component, seed_from


class TimestepSampler(Component):
    """Draws training timesteps and learns from the per-sample losses."""

    _native_type = _native.TimestepSampler
    _key = "train.timestep_sampler"
    _takes = ("run_seed",)

    def sample(self, batch_size: int, generator: Optional[torch.Generator] = None, device=None) -> torch.Tensor:
        """``batch_size`` timesteps (int64). With ``generator`` the draw is
        decided by it (as ``torch.randint(..., generator=g)`` would be); without,
        by the sampler's own generator (seeded by ``run_seed``)."""
        t = self._n.sample(batch_size, seed_from(generator))
        return t if device is None else t.to(device)

    def loss_weights(self, timesteps: torch.Tensor) -> torch.Tensor:
        """Per-sample weights (float32, on the CPU) to multiply the
        per-sample losses by: 1 unless the sampler debiases (``importance``)
        or re-weights (``min-snr``)."""
        return self._n.loss_weights(timesteps)

    def update(self, timesteps: torch.Tensor, losses: torch.Tensor, step: int, total_steps: int) -> None:
        """Feeds back the per-sample losses (any float tensor of shape
        ``[B]``, detached here) of the batch drawn at ``timesteps``; ``step``
        of ``total_steps`` drives the warm-up and annealing."""
        self._n.update(timesteps, losses, step, total_steps)

    def probs(self) -> torch.Tensor:
        """π(k) over the training timesteps (float32)."""
        return self._n.probs()

    def state_dict(self) -> dict:
        """The sampler's state (``torch.save``-able)."""
        return self._n.state_dict()

    def load_state_dict(self, state: dict) -> None:
        """Restores ``state_dict()``'s output (of a sampler of the same kind and options)."""
        self._n.load_state_dict(state)


class EpisodeSampler(Component):
    """Which trajectories form a batch (``uniform``, ``aln-reweight``), learned
    from the per-sample losses."""

    _native_type = _native.EpisodeSampler
    _key = "train.episode_sampler"
    _takes = ("run_seed",)

    def init(self, windows_per_episode: Sequence[int]) -> None:
        """Declares the episodes: how many training windows each has."""
        self._n.init([int(w) for w in windows_per_episode])

    def sample(self, batch_size: int, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """``batch_size`` episode indices (int64)."""
        return self._n.sample(batch_size, seed_from(generator))

    def update(
        self, episodes: torch.Tensor, timesteps: torch.Tensor, losses: torch.Tensor, step: int, total_steps: int
    ) -> None:
        """Feeds back a batch: per sample its episode, timestep and loss."""
        self._n.update(episodes, timesteps, losses, step, total_steps)

    def weights(self) -> torch.Tensor:
        """The current weight of each episode (float32)."""
        return self._n.weights()

    def state_dict(self) -> dict:
        """The sampler's state (``torch.save``-able)."""
        return self._n.state_dict()

    def load_state_dict(self, state: dict) -> None:
        """Restores ``state_dict()``'s output."""
        self._n.load_state_dict(state)


class EpisodeWindowSampler(torch.utils.data.Sampler):
    """A ``torch.utils.data.Sampler`` of training-window indices whose
    episodes an :class:`EpisodeSampler` draws (its current weights, batch by
    batch), the window uniformly within the episode. Windows are numbered
    episode by episode: window ``j`` of episode ``e`` is
    ``sum(windows_per_episode[:e]) + j`` (Diffusion Policy's SequenceSampler
    order). ``episode_of`` maps indices back for ``EpisodeSampler.update``."""

    def __init__(
        self,
        sampler: EpisodeSampler,
        windows_per_episode: Sequence[int],
        num_samples: int,
        batch_size: int,
        generator: Optional[torch.Generator] = None,
    ):
        if num_samples < 1 or batch_size < 1:
            raise ValueError("num_samples and batch_size must be at least 1")
        self.sampler = sampler
        self.windows = torch.as_tensor(list(windows_per_episode), dtype=torch.int64)
        self.ends = torch.cumsum(self.windows, 0)
        self.offsets = self.ends - self.windows
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.generator = generator
        sampler.init(self.windows.tolist())

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self) -> Iterator[int]:
        left = self.num_samples
        while left > 0:
            n = min(self.batch_size, left)
            eps = self.sampler.sample(n, self.generator)
            u = torch.rand(n, generator=self.generator, dtype=torch.float64)
            j = (u * self.windows[eps].to(torch.float64)).to(torch.int64)
            yield from (self.offsets[eps] + j).tolist()
            left -= n

    def episode_of(self, window_indices: torch.Tensor) -> torch.Tensor:
        """The episode of each window index (int64)."""
        return torch.searchsorted(self.ends, torch.as_tensor(window_indices, dtype=torch.int64), right=True)

