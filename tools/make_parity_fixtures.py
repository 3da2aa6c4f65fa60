#!/usr/bin/env python3
"""Regenerates the parity fixtures under tests/fixtures/parity/.

  (a) noise_schedulers.safetensors: diffusers' DDPMScheduler / DDIMScheduler
      reverse trajectories from given model outputs and noise, every
      intermediate sample recorded, plus add_noise and the beta/alpha tables.
  (a') noise_spacing.safetensors / .json: "trailing" and "linspace" timestep
      spacing: diffusers' raw timestep lists for every N_d (K = 100) and some
      (K = 1000), and reverse trajectories as in (a).
  (c) ../import/: a tiny DP policy state_dict (`model.*`, `normalizer.*`) and
      the same network as a LeRobot checkpoint dir (config.json +
      model.safetensors, LeRobot's parameter names and normaliser buffers),
      with inputs and PyTorch's outputs, for `vadf import` (tests/import.rs).
  (b) unet_<case>.safetensors: a tiny ConditionalUnet1D (Diffusion Policy's
      module, transcribed below since DP has no PyPI package) with fixed seeds:
      weights under DP's state_dict names, inputs and expected outputs.

Needs the venv's torch plus the pinned packages of scripts/requirements-tools.txt:
    $VADF_VENV/bin/pip install -r scripts/requirements-tools.txt
    python3 tools/make_parity_fixtures.py            # everything
    python3 tools/make_parity_fixtures.py spacing    # only (a')
    python3 tools/make_parity_fixtures.py import     # only (c)
The Rust tests (plugins/noise/tests/parity.rs, backbones/nn/tests/parity.rs)
read these files; rerun this script only when the cases change.
"""
import json
import os
import sys

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dp_reference import ConditionalUnet1D  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "tests", "fixtures", "parity")
SHAPE = (1, 4, 2)  # [B, horizon, action_dim]: small on purpose (fixture size)
STEPS = [100, 50, 37, 25, 10, 1]


# --------------------------------------------------------------------------
# (a) noise schedulers
# --------------------------------------------------------------------------
def make_scheduler(kind, cfg):
    common = dict(
        num_train_timesteps=cfg.get("num_train_timesteps", 100),
        beta_start=1e-4,
        beta_end=0.02,
        beta_schedule=cfg["beta_schedule"],
        clip_sample=cfg.get("clip_sample", True),
        clip_sample_range=cfg.get("clip_sample_range", 1.0),
        prediction_type=cfg["prediction_type"],
        steps_offset=cfg.get("steps_offset", 0),
        timestep_spacing=cfg.get("timestep_spacing", "leading"),
    )
    if kind == "ddpm":
        return DDPMScheduler(variance_type=cfg.get("variance_type", "fixed_small"), **common)
    return DDIMScheduler(set_alpha_to_one=cfg.get("set_alpha_to_one", True), **common)


def trajectory(kind, cfg, n_d, seed):
    """Runs diffusers' reverse process from given model outputs and noise."""
    sched = make_scheduler(kind, cfg)
    sched.set_timesteps(n_d)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(SHAPE, generator=g)
    scale = 1.5 if cfg["prediction_type"] == "sample" else 1.0
    outs, noises, samples = [], [], [x.clone()]
    eta = cfg.get("eta", 0.0)
    for t in sched.timesteps:
        t = int(t)
        mo = torch.randn(SHAPE, generator=g) * scale
        nz = torch.randn(SHAPE, generator=g)
        if kind == "ddpm":
            # diffusers' DDPM draws its own noise: hand it ours through a
            # generator-free path by replaying step() with the noise patched in.
            x = ddpm_step_with_noise(sched, mo, t, x, nz)
        else:
            x = sched.step(mo, t, x, eta=eta, variance_noise=nz if eta > 0 else None).prev_sample
        outs.append(mo)
        noises.append(nz)
        samples.append(x.clone())
    return (
        sched.timesteps.to(torch.int64).clone(),
        torch.stack(outs),
        torch.stack(noises),
        torch.stack(samples),
    )


def ddpm_step_with_noise(sched, model_output, t, sample, noise):
    """DDPMScheduler.step with `noise` as its variance noise.

    diffusers' DDPM step has no variance_noise argument; it calls
    diffusers.utils.torch_utils.randn_tensor. Patching that function for the
    call keeps diffusers' own arithmetic untouched.
    """
    import diffusers.schedulers.scheduling_ddpm as m

    orig = m.randn_tensor
    m.randn_tensor = lambda shape, **kw: noise.clone()
    try:
        return sched.step(model_output, t, sample).prev_sample
    finally:
        m.randn_tensor = orig


def scheduler_fixtures():
    tensors, cases = {}, []
    seed = 1000
    base = [
        (bs, pt)
        for bs in ["linear", "squaredcos_cap_v2"]
        for pt in ["epsilon", "sample"]
    ]
    for kind in ["ddpm", "ddim"]:
        todo = [(dict(beta_schedule=bs, prediction_type=pt), STEPS) for bs, pt in base]
        # options beyond the defaults, fewer step counts
        todo.append((dict(beta_schedule="linear", prediction_type="epsilon", clip_sample=False), [10, 3]))
        todo.append((dict(beta_schedule="squaredcos_cap_v2", prediction_type="epsilon", steps_offset=1), [10, 4]))
        todo.append((dict(beta_schedule="squaredcos_cap_v2", prediction_type="sample", clip_sample_range=0.5), [10]))
        if kind == "ddpm":
            todo.append((dict(beta_schedule="squaredcos_cap_v2", prediction_type="epsilon", variance_type="fixed_large"), [10]))
        else:
            todo.append((dict(beta_schedule="squaredcos_cap_v2", prediction_type="epsilon", set_alpha_to_one=False), [10, 1]))
            todo.append((dict(beta_schedule="linear", prediction_type="sample", eta=0.5), [10]))
        for cfg, steps in todo:
            for n_d in steps:
                seed += 1
                name = f"traj{len(cases):03d}"
                ts, mo, nz, xs = trajectory(kind, cfg, n_d, seed)
                tensors[f"{name}.timesteps"] = ts
                tensors[f"{name}.model_outputs"] = mo
                if kind == "ddpm" or cfg.get("eta", 0.0) > 0:
                    tensors[f"{name}.noise"] = nz
                tensors[f"{name}.samples"] = xs
                cases.append(dict(name=name, scheduler=kind, n_denoise_steps=n_d, config=cfg))

    for bs in ["linear", "squaredcos_cap_v2"]:
        s = DDPMScheduler(num_train_timesteps=100, beta_schedule=bs)
        tensors[f"table.{bs}.betas"] = s.betas.clone()
        tensors[f"table.{bs}.alphas_cumprod"] = s.alphas_cumprod.clone()
        g = torch.Generator().manual_seed(7)
        x0 = torch.randn((5, 4, 2), generator=g)
        noise = torch.randn((5, 4, 2), generator=g)
        t = torch.tensor([0, 1, 50, 98, 99], dtype=torch.int64)
        tensors[f"add_noise.{bs}.original"] = x0
        tensors[f"add_noise.{bs}.noise"] = noise
        tensors[f"add_noise.{bs}.timesteps"] = t
        tensors[f"add_noise.{bs}.expected"] = s.add_noise(x0, noise, t)

    tensors = {k: v.contiguous() for k, v in tensors.items()}
    save_file(tensors, os.path.join(OUT, "noise_schedulers.safetensors"),
              metadata={"cases": json.dumps(cases)})
    with open(os.path.join(OUT, "noise_schedulers.json"), "w") as f:
        json.dump(cases, f, indent=1)
        f.write("\n")
    print(f"noise_schedulers.safetensors: {len(cases)} trajectories")


# --------------------------------------------------------------------------
# (a') trailing / linspace spacing
# --------------------------------------------------------------------------
class _ForcedRatio:
    """Stands in for DDIMScheduler.num_inference_steps inside one step() call.

    DDIMScheduler.step computes `prev_timestep = timestep -
    num_train_timesteps // self.num_inference_steps` whatever the spacing, so
    with trailing / linspace spacing it lands between the process's
    timesteps. vadf-noise steps to the next timestep of the list instead;
    this object makes `K // num_inference_steps` equal `t - next`, so the
    fixture is diffusers' own step arithmetic on the intended transition.
    """

    def __init__(self, d):
        self.d = d

    def __rfloordiv__(self, other):
        return self.d


def intended_timesteps(sched, n_d):
    """diffusers' list, cut to n_d values (0.42.1's trailing spacing returns
    n_d + 1 values, the last -1, for some n_d)."""
    sched.set_timesteps(n_d)
    ts = [int(t) for t in sched.timesteps]
    return ts[:n_d], len(ts) == n_d


def spacing_trajectory(kind, cfg, n_d, seed):
    sched = make_scheduler(kind, cfg)
    ts, diffusers_list_ok = intended_timesteps(sched, n_d)
    k = sched.config.num_train_timesteps
    if kind == "ddpm":
        # DDPM's previous_timestep follows the list; a cut list goes in as
        # custom timesteps (same arithmetic, same previous-timestep rule)
        source = "diffusers"
        if not diffusers_list_ok:
            sched.set_timesteps(timesteps=ts)
            source = "diffusers, custom timesteps = first n_d of its list"
    else:
        uniform = all(a - b == k // n_d for a, b in zip(ts, ts[1:])) and ts[-1] - k // n_d < 0
        source = "diffusers" if uniform and diffusers_list_ok else \
            "diffusers step arithmetic, previous timestep = next of the list"
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(SHAPE, generator=g)
    scale = 1.5 if cfg["prediction_type"] == "sample" else 1.0
    outs, noises, samples = [], [], [x.clone()]
    for i, t in enumerate(ts):
        mo = torch.randn(SHAPE, generator=g) * scale
        nz = torch.randn(SHAPE, generator=g)
        if kind == "ddpm":
            x = ddpm_step_with_noise(sched, mo, t, x, nz)
        else:
            if source != "diffusers":
                nxt = ts[i + 1] if i + 1 < len(ts) else -1
                sched.num_inference_steps = _ForcedRatio(t - nxt)
            x = sched.step(mo, t, x, eta=0.0).prev_sample
        outs.append(mo)
        noises.append(nz)
        samples.append(x.clone())
    return (torch.tensor(ts, dtype=torch.int64), torch.stack(outs), torch.stack(noises),
            torch.stack(samples), source)


def spacing_fixtures():
    tensors, cases = {}, []
    seed = 5000
    for kind in ["ddpm", "ddim"]:
        todo = []
        for spacing, steps in [("trailing", [50, 40, 37, 33, 29, 25, 20, 10, 7, 3, 1]),
                               ("linspace", [50, 37, 20, 10, 2, 1])]:
            todo.append((dict(beta_schedule="squaredcos_cap_v2", prediction_type="epsilon",
                              timestep_spacing=spacing), steps))
            todo.append((dict(beta_schedule="linear", prediction_type="sample",
                              timestep_spacing=spacing), [31, 10]))
        if kind == "ddim":
            todo.append((dict(beta_schedule="squaredcos_cap_v2", prediction_type="epsilon",
                              timestep_spacing="trailing", set_alpha_to_one=False), [37, 10]))
        for cfg, steps in todo:
            for n_d in steps:
                seed += 1
                name = f"spc{len(cases):03d}"
                ts, mo, nz, xs, source = spacing_trajectory(kind, cfg, n_d, seed)
                tensors[f"{name}.timesteps"] = ts
                tensors[f"{name}.model_outputs"] = mo
                if kind == "ddpm":
                    tensors[f"{name}.noise"] = nz
                tensors[f"{name}.samples"] = xs
                cases.append(dict(name=name, scheduler=kind, n_denoise_steps=n_d, config=cfg,
                                  source=source))
    lists = []
    for spacing in ["trailing", "linspace"]:
        for k, ns in [(100, range(1, 101)),
                      (1000, [1, 3, 7, 29, 37, 48, 96, 100, 333])]:
            s = DDPMScheduler(num_train_timesteps=k, timestep_spacing=spacing)
            for n in ns:
                s.set_timesteps(n)
                lists.append(dict(k=k, spacing=spacing, n=n,
                                  diffusers=[int(t) for t in s.timesteps]))
    tensors = {k: v.contiguous() for k, v in tensors.items()}
    save_file(tensors, os.path.join(OUT, "noise_spacing.safetensors"))
    with open(os.path.join(OUT, "noise_spacing.json"), "w") as f:
        json.dump(dict(trajectories=cases, timestep_lists=lists), f, separators=(",", ":"))
        f.write("\n")
    cut = [(d["k"], d["n"]) for d in lists if len(d["diffusers"]) != d["n"]]
    print(f"noise_spacing.safetensors: {len(cases)} trajectories; "
          f"{len(lists)} timestep lists, diffusers returns n + 1 values for (K, n) = {cut}")


# --------------------------------------------------------------------------
# (b) ConditionalUnet1D: Diffusion Policy's module, transcribed in
#     tools/dp_reference.py
# --------------------------------------------------------------------------
UNET_CASES = {
    # name: (constructor kwargs, horizon, batch)
    "unet_scale": (dict(input_dim=2, global_cond_dim=6, diffusion_step_embed_dim=8,
                        down_dims=[8, 16], kernel_size=5, n_groups=4, cond_predict_scale=True), 16, 3),
    "unet_bias": (dict(input_dim=3, global_cond_dim=4, diffusion_step_embed_dim=8,
                       down_dims=[8, 16, 24], kernel_size=3, n_groups=4, cond_predict_scale=False), 8, 2),
}


def unet_fixtures():
    for name, (kw, horizon, batch) in UNET_CASES.items():
        torch.manual_seed(0)
        net = ConditionalUnet1D(**kw)
        with torch.no_grad():
            # perturb every parameter (GroupNorm's ones/zeros included) so the
            # test sees each one
            for p in net.parameters():
                p.add_(0.1 * torch.randn_like(p))
        net.eval()
        g = torch.Generator().manual_seed(1)
        sample = torch.randn((batch, horizon, kw["input_dim"]), generator=g)
        global_cond = torch.randn((batch, kw["global_cond_dim"]), generator=g)
        timesteps = torch.tensor([0, 37, 99][:batch], dtype=torch.int64)
        with torch.no_grad():
            out = net(sample, timesteps, global_cond=global_cond)
        tensors = {f"weights.{k}": v.contiguous() for k, v in net.state_dict().items()}
        tensors["input.sample"] = sample
        tensors["input.timesteps"] = timesteps
        tensors["input.global_cond"] = global_cond
        tensors["expected.output"] = out.contiguous()
        meta = dict(kw)
        meta["horizon"] = horizon
        meta["n_parameters"] = sum(p.numel() for p in net.parameters())
        save_file(tensors, os.path.join(OUT, f"{name}.safetensors"),
                  metadata={"config": json.dumps(meta)})
        with open(os.path.join(OUT, f"{name}.json"), "w") as f:
            json.dump(meta, f, indent=1)
            f.write("\n")
        print(f"{name}.safetensors: {meta['n_parameters']} parameters")

    # the Push-T low-dim DP-C network: only its parameter count (the figure in benches/README.md)
    full = ConditionalUnet1D(input_dim=2, global_cond_dim=40, diffusion_step_embed_dim=256,
                             down_dims=[256, 512, 1024], kernel_size=5, n_groups=8,
                             cond_predict_scale=True)
    print("Push-T DP-C parameters:", sum(p.numel() for p in full.parameters()))


# --------------------------------------------------------------------------
# (c) import fixtures
# --------------------------------------------------------------------------
IMPORT_DIR = os.path.join(ROOT, "tests", "fixtures", "import")
IMPORT_NET = dict(input_dim=2, global_cond_dim=6, diffusion_step_embed_dim=8, down_dims=[8, 16],
                  kernel_size=5, n_groups=4, cond_predict_scale=True)
IMPORT_DIMS = dict(state_dim=3, action_dim=2, horizon=8, n_obs_steps=2, n_action_steps=4)


def dp_to_lerobot_name(name):
    """Inverse of vadf_dp_unet::names::lerobot_to_dp_name (as its
    dp_to_lerobot_name): DP's names as LeRobot's
    DiffusionConditionalUnet1d spells them (conv1/conv2 for blocks.0/blocks.1,
    bare sampling convs)."""
    parts = name.split(".")
    out = []
    i = 0
    while i < len(parts):
        if parts[i] == "blocks" and i + 1 < len(parts) and parts[i + 1] in ("0", "1"):
            out.append("conv1" if parts[i + 1] == "0" else "conv2")
            i += 2
            continue
        if parts[0] in ("down_modules", "up_modules") and i == 3 and parts[2] == "2" and parts[3] == "conv":
            i += 1
            continue
        out.append(parts[i])
        i += 1
    return ".".join(out)


def dp_limits(x):
    """DP's _fit, mode "limits", fit_offset=True, range_eps=1e-4."""
    lo, hi = x.min(dim=0).values, x.max(dim=0).values
    rng = hi - lo
    ignore = rng < 1e-4
    rng[ignore] = 2.0
    scale = 2.0 / rng
    offset = -1.0 - scale * lo
    offset[ignore] = 0.0 - lo[ignore]
    return scale, offset, lo, hi


def import_fixtures():
    os.makedirs(os.path.join(IMPORT_DIR, "lerobot"), exist_ok=True)
    torch.manual_seed(3)
    net = ConditionalUnet1D(**IMPORT_NET)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    net.eval()
    d = IMPORT_DIMS
    g = torch.Generator().manual_seed(4)
    raw_obs = torch.randn((500, d["state_dim"]), generator=g) * torch.tensor([3.0, 0.5, 10.0]) + 2.0
    raw_act = torch.rand((500, d["action_dim"]), generator=g) * 512.0
    o_scale, o_offset, o_min, o_max = dp_limits(raw_obs)
    a_scale, a_offset, a_min, a_max = dp_limits(raw_act)
    b = 3
    obs = torch.randn((b, d["n_obs_steps"], d["state_dim"]), generator=g)  # normalised
    sample = torch.randn((b, d["horizon"], d["action_dim"]), generator=g)
    timestep = torch.tensor([0, 42, 99], dtype=torch.int64)
    with torch.no_grad():
        out = net(sample, timestep, global_cond=obs.reshape(b, -1))
    sd = net.state_dict()

    # DP policy state_dict: model.*, normalizer.params_dict.{obs,action}.*
    dp = {f"model.{k}": v for k, v in sd.items()}
    for key, (sc, of, lo, hi, x) in dict(obs=(o_scale, o_offset, o_min, o_max, raw_obs),
                                          action=(a_scale, a_offset, a_min, a_max, raw_act)).items():
        base = f"normalizer.params_dict.{key}"
        dp[f"{base}.scale"] = sc
        dp[f"{base}.offset"] = of
        dp[f"{base}.input_stats.min"] = lo
        dp[f"{base}.input_stats.max"] = hi
        dp[f"{base}.input_stats.mean"] = x.mean(dim=0)
        dp[f"{base}.input_stats.std"] = x.std(dim=0)
    save_file({k: v.contiguous() for k, v in dp.items()}, os.path.join(IMPORT_DIR, "dp_policy.safetensors"))

    # LeRobot: diffusion.unet.* plus Normalize / Unnormalize buffers (min_max)
    lr = {f"diffusion.unet.{dp_to_lerobot_name(k)}": v for k, v in sd.items()}
    lr["normalize_inputs.buffer_observation_state.min"] = o_min
    lr["normalize_inputs.buffer_observation_state.max"] = o_max
    for m in ["normalize_targets", "unnormalize_outputs"]:
        lr[f"{m}.buffer_action.min"] = a_min.clone()
        lr[f"{m}.buffer_action.max"] = a_max.clone()
    save_file({k: v.contiguous() for k, v in lr.items()},
              os.path.join(IMPORT_DIR, "lerobot", "model.safetensors"))
    lr_cfg = dict(type="diffusion", n_obs_steps=d["n_obs_steps"], horizon=d["horizon"],
                  n_action_steps=d["n_action_steps"],
                  input_features={"observation.state": dict(type="STATE", shape=[d["state_dim"]])},
                  output_features={"action": dict(type="ACTION", shape=[d["action_dim"]])},
                  normalization_mapping=dict(STATE="MIN_MAX", ACTION="MIN_MAX"),
                  down_dims=IMPORT_NET["down_dims"], kernel_size=IMPORT_NET["kernel_size"],
                  n_groups=IMPORT_NET["n_groups"],
                  diffusion_step_embed_dim=IMPORT_NET["diffusion_step_embed_dim"],
                  use_film_scale_modulation=IMPORT_NET["cond_predict_scale"],
                  noise_scheduler_type="DDPM", num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                  beta_start=0.0001, beta_end=0.02, prediction_type="epsilon", clip_sample=True,
                  clip_sample_range=1.0)
    with open(os.path.join(IMPORT_DIR, "lerobot", "config.json"), "w") as f:
        json.dump(lr_cfg, f, indent=1)
        f.write("\n")

    # inputs for `vadf inspect forward` and the expected outputs / normalisers
    lr_scale = lambda lo, hi: 2.0 / (hi - lo + 1e-8)  # noqa: E731
    expected = dict(sample=sample, timestep=timestep, obs=obs, output=out.contiguous(),
                    dp_obs_scale=o_scale, dp_obs_offset=o_offset,
                    dp_action_scale=a_scale, dp_action_offset=a_offset,
                    lerobot_obs_scale=lr_scale(o_min, o_max),
                    lerobot_obs_offset=-lr_scale(o_min, o_max) * o_min - 1.0,
                    lerobot_action_scale=lr_scale(a_min, a_max),
                    lerobot_action_offset=-lr_scale(a_min, a_max) * a_min - 1.0)
    save_file({k: v.contiguous() for k, v in expected.items()}, os.path.join(IMPORT_DIR, "expected.safetensors"))
    print("import fixtures:", len(sd), "U-Net tensors,", sum(v.numel() for v in sd.values()), "parameters")


if __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    parts = sys.argv[1:] or ["schedulers", "spacing", "unet", "import"]
    if "schedulers" in parts:
        scheduler_fixtures()
    if "spacing" in parts:
        spacing_fixtures()
    if "unet" in parts:
        unet_fixtures()
    if "import" in parts:
        import_fixtures()
