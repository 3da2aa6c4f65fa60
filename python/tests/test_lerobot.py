"""vadf.lerobot.AlnHooks on the PyPI lerobot's DiffusionPolicy (in a
subprocess: lerobot's packages stay off this process's path)."""

from conftest import ROOT, run_python

CHECK = r'''
import sys, torch
sys.path.insert(0, sys.argv[1])
from lerobot_aln import build_policy, windows
import vadf
from vadf.aln import TimestepSampler
from vadf.lerobot import AlnHooks

torch.manual_seed(0)
demos = vadf.data.Dataset("sim-expert", task="pick-place", episodes=4).load()
batch = next(windows(demos, 8, torch.Generator().manual_seed(0)))
policy = build_policy()
sampler = TimestepSampler("importance", num_train_timesteps=100, debias=True)
hooks = AlnHooks(policy, sampler, generator=torch.Generator().manual_seed(3))
# registered after the hooks': sees the timesteps the network is called with
seen = []
policy.diffusion.unet.register_forward_pre_hook(lambda m, a: seen.append(a[1].clone()))
loss, per_sample, t = hooks.loss(batch)
# the network saw vadf's draw, the generator decided it, the loss is importance-weighted
assert torch.equal(seen[-1], t), (seen[-1], t)
assert torch.equal(t, sampler.sample(8, torch.Generator().manual_seed(3)))
w = sampler.loss_weights(t)
assert torch.allclose(loss, (per_sample * w).mean()) and not torch.allclose(w, torch.ones(8))
# and the unweighted mean is LeRobot's own loss (checked inside loss() too)
loss.backward()
assert all(p.grad is not None for p in policy.diffusion.unet.parameters() if p.requires_grad)
hooks.remove()
seen.clear()
lerobot_loss, _ = policy.forward(batch)
assert not any(torch.equal(s, t) for s in seen)  # removed: LeRobot draws its own again
try:
    AlnHooks(policy, TimestepSampler("uniform", num_train_timesteps=50))
except ValueError as e:
    assert "num_train_timesteps=100" in str(e)
else:
    raise AssertionError("a sampler of the wrong size was accepted")
print("ok")
'''


def test_hooks_replace_the_draw_and_reproduce_lerobots_loss(reference_py):
    out = run_python(["-c", CHECK, str(ROOT / "examples" / "python")], pythonpath=reference_py)
    assert out.strip().endswith("ok")
