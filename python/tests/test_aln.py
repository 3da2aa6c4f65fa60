"""vadf.aln: every sampler through the bindings, on torch tensors."""

import pytest
import torch

import vadf
from vadf import _native
from vadf.aln import EpisodeSampler, EpisodeWindowSampler, TimestepSampler

K = 100
BAND = slice(60, 80)


def landscape(t: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Loss 5 inside the band, 1 outside, plus noise (plugins/aln/tests/samplers.rs)."""
    base = torch.where((t >= 60) & (t < 80), 5.0, 1.0)
    return (base + 0.3 * torch.randn(t.shape, generator=g)).clamp(min=0)


def train(s: TimestepSampler, steps: int = 300, batch: int = 64) -> TimestepSampler:
    g = torch.Generator().manual_seed(11)
    for step in range(steps):
        t = s.sample(batch, generator=g)
        s.update(t, landscape(t, g), step, steps)
    return s


@pytest.mark.parametrize("kind", ["uniform", "importance", "aln", "min-snr", "kim"])
def test_every_sampler_draws_int64_timesteps_in_range_and_learns_without_error(kind):
    s = TimestepSampler(kind, num_train_timesteps=K)
    g = torch.Generator().manual_seed(0)
    t = s.sample(256, generator=g)
    assert t.dtype == torch.int64 and t.shape == (256,)
    assert 0 <= int(t.min()) and int(t.max()) < K
    # the caller's generator decides the draw
    assert torch.equal(t, s.sample(256, generator=torch.Generator().manual_seed(0)))
    w = s.loss_weights(t)
    assert w.dtype == torch.float32 and w.shape == (256,) and bool((w > 0).all())
    s.update(t, torch.rand(256, generator=g), 0, 10)
    p = s.probs()
    assert p.shape == (K,) and abs(float(p.sum()) - 1) < 1e-4


def test_aln_moves_mass_to_the_high_loss_band():
    # λ = 1 (a weak entropy bonus): the band's 20% of timesteps gets most of π
    s = train(TimestepSampler("aln", num_train_timesteps=K, entropy_coef=1.0, warmup_steps=20, run_seed=3))
    assert float(s.probs()[BAND].sum()) > 0.5
    # flipped sign: away from it
    s = train(
        TimestepSampler("aln", num_train_timesteps=K, entropy_coef=1.0, warmup_steps=20, reward_sign="low-loss", run_seed=3)
    )
    assert float(s.probs()[BAND].sum()) < 0.08


def test_state_round_trips_through_torch_save(tmp_path):
    a = train(TimestepSampler("aln", num_train_timesteps=K, entropy_coef=1.0, warmup_steps=20), steps=40)
    path = tmp_path / "sampler.pt"
    torch.save({"sampler": a.state_dict()}, path)
    b = TimestepSampler("aln", num_train_timesteps=K, entropy_coef=1.0, warmup_steps=20)
    assert not torch.allclose(a.probs(), b.probs())
    b.load_state_dict(torch.load(path)["sampler"])
    assert torch.allclose(a.probs(), b.probs())
    assert torch.equal(a.sample(64, torch.Generator().manual_seed(5)), b.sample(64, torch.Generator().manual_seed(5)))
    # and both keep learning the same way
    t = torch.arange(64) % K
    for s in (a, b):
        s.update(t, torch.linspace(0, 1, 64), 40, 100)
    assert torch.allclose(a.probs(), b.probs())


def test_a_state_of_another_kind_is_refused():
    u = TimestepSampler("uniform", num_train_timesteps=K)
    with pytest.raises(vadf.InvalidError, match="`uniform` sampler; this one is `aln`"):
        TimestepSampler("aln", num_train_timesteps=K).load_state_dict(u.state_dict())


def test_tensors_cross_without_a_copy():
    x = torch.randn(1000)
    assert _native.data_ptr(x) == x.data_ptr()
    view = x[10:20]
    assert _native.data_ptr(view) == view.data_ptr()


def test_errors_are_vadf_exceptions_with_the_cli_messages():
    with pytest.raises(vadf.UnknownPluginError, match="unknown timestep-sampler plugin `alm`; valid choices: .*aln"):
        TimestepSampler("alm")
    with pytest.raises(vadf.ConfigError, match="entropy_coeff"):
        TimestepSampler("aln", entropy_coeff=1.0)
    s = TimestepSampler("aln", num_train_timesteps=K)
    with pytest.raises(vadf.VadfError, match="losses"):
        s.update(torch.zeros(4, dtype=torch.int64), torch.zeros(3), 0, 10)
    with pytest.raises(vadf.VadfError):
        s.update(torch.full((2,), K), torch.zeros(2), 0, 10)
    with pytest.raises(vadf.PluginError, match="loss of sample 1 is NaN"):
        s.update(torch.zeros(2, dtype=torch.int64), torch.tensor([1.0, float("nan")]), 0, 10)
    assert issubclass(vadf.UnknownPluginError, vadf.ConfigError) and issubclass(vadf.ConfigError, vadf.VadfError)


def test_from_config_reads_the_table_and_applies_overrides():
    s = TimestepSampler.from_config(
        str(__import__("conftest").CONFIGS / "demo.toml"), overrides=["train.timestep_sampler.warmup_steps=3"]
    )
    assert s.kind == "aln" and s.probs().shape == (100,)


def test_reweight_raises_noisy_episodes_and_the_torch_sampler_follows_the_weights():
    n = 20
    windows = [10 + i % 3 for i in range(n)]
    es = EpisodeSampler("aln-reweight")
    g = torch.Generator().manual_seed(8)
    loader_sampler = EpisodeWindowSampler(es, windows, num_samples=32 * 300, batch_size=32, generator=g)
    idx = torch.tensor(list(loader_sampler))
    assert int(idx.min()) >= 0 and int(idx.max()) < sum(windows)
    eps = loader_sampler.episode_of(idx)
    ends = torch.cumsum(torch.tensor(windows), 0)
    starts = ends - torch.tensor(windows)
    assert bool(((idx >= starts[eps]) & (idx < ends[eps])).all())
    for step in range(300):
        e = es.sample(32, generator=g)
        loss = torch.where(e < 5, 3.0, 1.0) + 0.5 * torch.randn(32, generator=g)
        es.update(e, torch.zeros(32, dtype=torch.int64), loss.clamp(min=0), step, 300)
    w = es.weights()
    assert float(w[:5].min()) > float(w[5:].max())
    drawn = loader_sampler.episode_of(torch.tensor(list(loader_sampler)))
    share = sum(windows[:5]) / sum(windows)
    assert float((drawn < 5).double().mean()) > 1.3 * share
