"""vadf.noise: DDPM / DDIM on torch tensors."""

import pytest
import torch

import vadf
from vadf.noise import NoiseScheduler

TABLE = dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon")


def test_add_noise_is_the_closed_form():
    n = NoiseScheduler("ddpm", **TABLE)
    assert n.num_train_timesteps == 100 and n.prediction_type == "epsilon" and n.needs_variance_noise
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.rand(4, 16, 3, generator=g) * 2 - 1, torch.randn(4, 16, 3, generator=g)
    t = torch.tensor([0, 10, 50, 99])
    a = n.alphas_cumprod[t].to(torch.float32).view(-1, 1, 1)
    assert torch.allclose(n.add_noise(x0, eps, t), a.sqrt() * x0 + (1 - a).sqrt() * eps, atol=1e-6)


@pytest.mark.parametrize("steps", [1, 10, 25])
def test_ddim_with_the_true_noise_recovers_the_sample(steps):
    # η = 0: when the model output is the noise itself at every step, each
    # step lands on sqrt(ᾱ') x0 + sqrt(1-ᾱ') ε, and the last on x0
    n = NoiseScheduler("ddim", **TABLE, timestep_spacing="trailing")
    assert not n.needs_variance_noise
    g = torch.Generator().manual_seed(1)
    x0, eps = torch.rand(2, 16, 3, generator=g) * 2 - 1, torch.randn(2, 16, 3, generator=g)
    ts = n.timesteps(steps)
    assert len(ts) == steps and ts == sorted(ts, reverse=True)
    x = n.add_noise(x0, eps, torch.full((2,), ts[0]))
    for k in ts:
        x = n.step(eps, k, x, steps)
    assert torch.allclose(x, x0, atol=1e-3)  # float32 over up to 25 steps


def test_ddpm_steps_follow_the_generator():
    n = NoiseScheduler("ddpm", **TABLE)
    x = torch.randn(1, 16, 3)
    out = [n.step(torch.zeros_like(x), 50, x, 100, generator=torch.Generator().manual_seed(s)) for s in (0, 0, 1)]
    assert torch.equal(out[0], out[1]) and not torch.equal(out[0], out[2])


def test_bad_input_raises():
    with pytest.raises(vadf.ConfigError, match="beta_schedule"):
        NoiseScheduler("ddpm", num_train_timesteps=100, beta_schedule="cosine-ish")
    n = NoiseScheduler("ddim", **TABLE)
    with pytest.raises(vadf.VadfError):
        n.timesteps(0)
    with pytest.raises(vadf.VadfError):
        n.add_noise(torch.zeros(2, 4), torch.zeros(3, 4), torch.zeros(2, dtype=torch.int64))
