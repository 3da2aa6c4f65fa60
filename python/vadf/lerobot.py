"""ALN inside LeRobot's ``DiffusionPolicy`` training, through hooks on the
policy object (LeRobot itself is not forked or patched).

LeRobot's ``DiffusionModel.compute_loss`` draws ``timesteps`` with
``torch.randint`` and returns the mean loss. :class:`AlnHooks` makes the
draw vadf's and gives back the per-sample losses ALN learns from:

- the noise scheduler's ``add_noise(trajectory, eps, timesteps)`` is wrapped
  to replace ``timesteps`` by ``sampler.sample(B)`` and remember ``eps``;
- a forward pre-hook on ``diffusion.unet`` gives the network those same
  timesteps, and a forward hook keeps its prediction;
- ``loss(batch)`` runs the policy's own ``forward`` and recomputes from the
  kept prediction the per-sample losses (the same MSE, target and padding
  mask as ``compute_loss``; LeRobot only returns their mean), checks on the
  first call that their mean is LeRobot's loss (once: the comparison would
  sync a GPU every step), and returns the loss weighted by
  ``sampler.loss_weights`` (1 for ``aln``).

Tested against the PyPI ``lerobot`` (python/tests/test_lerobot.py)."""

import os
import sys
import types
from typing import Any, Dict, Optional, Tuple

import torch
import torch.nn.functional as F

from .aln import TimestepSampler


def import_diffusion_policy():
    """``(DiffusionConfig, DiffusionPolicy, FeatureType, PolicyFeature)`` of
    the installed lerobot. LeRobot 0.4.4's ``lerobot.policies`` imports every
    policy, and its groot policy fails with transformers 5; the package path
    is set up without that ``__init__``, then only the diffusion policy is imported."""
    import lerobot

    if "lerobot.policies" not in sys.modules:
        pkg = types.ModuleType("lerobot.policies")
        pkg.__path__ = [os.path.join(os.path.dirname(lerobot.__file__), "policies")]
        sys.modules["lerobot.policies"] = pkg
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    return DiffusionConfig, DiffusionPolicy, FeatureType, PolicyFeature


class AlnHooks:
    """Installs the hooks on ``policy`` (a LeRobot ``DiffusionPolicy``);
    ``remove()`` restores it."""

    def __init__(self, policy: Any, sampler: TimestepSampler, generator: Optional[torch.Generator] = None):
        self.policy = policy
        self.sampler = sampler
        self.generator = generator
        model = policy.diffusion
        k = model.noise_scheduler.config.num_train_timesteps
        if sampler.probs().numel() != k:
            raise ValueError(
                f"the sampler has {sampler.probs().numel()} timesteps, the policy's noise scheduler {k}: "
                f"build it with num_train_timesteps={k}"
            )
        self._scheduler = model.noise_scheduler
        self._add_noise = self._scheduler.add_noise
        self._scheduler.add_noise = self._drawn_add_noise
        self._handles = [
            model.unet.register_forward_pre_hook(self._swap_timesteps),
            model.unet.register_forward_hook(self._keep_prediction),
        ]
        self._t: Optional[torch.Tensor] = None
        self._eps: Optional[torch.Tensor] = None
        self._pred: Optional[torch.Tensor] = None
        self._checked = False

    def _drawn_add_noise(self, trajectory: torch.Tensor, eps: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        self._t = self.sampler.sample(trajectory.shape[0], self.generator, device=trajectory.device)
        self._eps = eps
        return self._add_noise(trajectory, eps, self._t)

    def _swap_timesteps(self, module, args):
        if self._t is None:  # inference (generate_actions) uses its own timesteps
            return None
        x, _timesteps, *rest = args
        return (x, self._t, *rest)

    def _keep_prediction(self, module, args, output):
        if self._t is not None:
            self._pred = output

    def loss(self, batch: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(weighted loss to backpropagate, per-sample losses (detached), timesteps)``."""
        self._t = self._eps = self._pred = None
        try:
            lerobot_loss, _ = self.policy.forward(batch)
            if self._pred is None or self._eps is None:
                raise RuntimeError("the hooks saw no training forward: is this LeRobot's DiffusionPolicy?")
            cfg = self.policy.config
            target = self._eps if cfg.prediction_type == "epsilon" else batch["action"]
            elem = F.mse_loss(self._pred, target, reduction="none")
            if cfg.do_mask_loss_for_padding:
                elem = elem * (~batch["action_is_pad"]).unsqueeze(-1)
            per_sample = elem.mean(dim=(1, 2))
            if not self._checked and not torch.allclose(per_sample.mean(), lerobot_loss, rtol=1e-5, atol=1e-7):
                raise RuntimeError(
                    f"the per-sample losses (mean {float(per_sample.mean())}) do not reproduce LeRobot's loss "
                    f"({float(lerobot_loss)}): this LeRobot computes its loss differently"
                )
            self._checked = True
            w = self.sampler.loss_weights(self._t.cpu()).to(per_sample)
            return (per_sample * w).mean(), per_sample.detach(), self._t
        finally:
            self._t = None

    def remove(self) -> None:
        """Takes the hooks off the policy."""
        self._scheduler.add_noise = self._add_noise
        for h in self._handles:
            h.remove()
