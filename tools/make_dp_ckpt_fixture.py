#!/usr/bin/env python3
"""Writes tests/fixtures/import/dp_workspace.ckpt and dpt_workspace.ckpt: Diffusion Policy workspace
checkpoint as DP's `BaseWorkspace.save_checkpoint` writes it
(`torch.save({'cfg', 'state_dicts': {'model', 'ema_model'}, 'pickles'},
pickle_module=dill)`), with the hydra config of DP's
`train_diffusion_unet_lowdim_workspace.yaml` (its interpolations unresolved,
as OmegaConf pickles them) at the size of tests/fixtures/import/tiny.toml,
and the DP-named tiny policy state_dict of dp_policy.safetensors as both
state_dicts; and the same for DP-T (`train_diffusion_transformer_lowdim_workspace.yaml`
at the size of dpt-tiny.toml, the state_dict of ../parity/dpt_tiny.safetensors
with identity normalisers).

    pip install --target /tmp/omegadeps omegaconf==2.3.0 dill==0.4.0
    PYTHONPATH=/tmp/omegadeps .venv/bin/python tools/make_dp_ckpt_fixture.py
"""
import os

import dill
import torch
from omegaconf import OmegaConf
from safetensors.torch import load_file

HERE = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "import")

CFG = {
    "name": "train_diffusion_unet_lowdim",
    "_target_": "diffusion_policy.workspace.train_diffusion_unet_lowdim_workspace.TrainDiffusionUnetLowdimWorkspace",
    "task": {"name": "tiny", "obs_dim": 3, "action_dim": 2},
    "obs_dim": "${task.obs_dim}",
    "action_dim": "${task.action_dim}",
    "task_name": "${task.name}",
    "exp_name": "default",
    "horizon": 8,
    "n_obs_steps": 2,
    "n_action_steps": 4,
    "n_latency_steps": 0,
    "past_action_visible": False,
    "keypoint_visible_rate": 1.0,
    "obs_as_local_cond": False,
    "obs_as_global_cond": True,
    "pred_action_steps_only": False,
    "policy": {
        "_target_": "diffusion_policy.policy.diffusion_unet_lowdim_policy.DiffusionUnetLowdimPolicy",
        "model": {
            "_target_": "diffusion_policy.model.diffusion.conditional_unet1d.ConditionalUnet1D",
            "input_dim": "${eval: ${task.action_dim} if ${obs_as_local_cond} or ${obs_as_global_cond} else ${task.obs_dim} + ${task.action_dim}}",
            "local_cond_dim": "${eval: ${task.obs_dim} if ${obs_as_local_cond} else None}",
            "global_cond_dim": "${eval: ${task.obs_dim}*${n_obs_steps} if ${obs_as_global_cond} else None}",
            "diffusion_step_embed_dim": 8,
            "down_dims": [8, 16],
            "kernel_size": 5,
            "n_groups": 4,
            "cond_predict_scale": True,
        },
        "noise_scheduler": {
            "_target_": "diffusers.schedulers.scheduling_ddpm.DDPMScheduler",
            "num_train_timesteps": 100,
            "beta_start": 0.0001,
            "beta_end": 0.02,
            "beta_schedule": "squaredcos_cap_v2",
            "variance_type": "fixed_small",
            "clip_sample": True,
            "prediction_type": "epsilon",
        },
        "horizon": "${horizon}",
        "obs_dim": "${obs_dim}",
        "action_dim": "${action_dim}",
        "n_action_steps": "${eval:'${n_action_steps}+${n_latency_steps}'}",
        "n_obs_steps": "${n_obs_steps}",
        "num_inference_steps": 100,
        "obs_as_local_cond": "${obs_as_local_cond}",
        "obs_as_global_cond": "${obs_as_global_cond}",
        "pred_action_steps_only": "${pred_action_steps_only}",
        "oa_step_convention": True,
    },
    "ema": {"_target_": "diffusion_policy.model.diffusion.ema_model.EMAModel", "power": 0.75},
    "training": {"seed": 42, "device": "cuda:0", "num_epochs": 5000},
}


DPT_CFG = {
    "name": "train_diffusion_transformer_lowdim",
    "_target_": "diffusion_policy.workspace.train_diffusion_transformer_lowdim_workspace.TrainDiffusionTransformerLowdimWorkspace",
    "task": {"name": "tiny", "obs_dim": 3, "action_dim": 2},
    "obs_dim": "${task.obs_dim}",
    "action_dim": "${task.action_dim}",
    "horizon": 6,
    "n_obs_steps": 2,
    "n_action_steps": 4,
    "n_latency_steps": 0,
    "past_action_visible": False,
    "obs_as_cond": True,
    "pred_action_steps_only": False,
    "policy": {
        "_target_": "diffusion_policy.policy.diffusion_transformer_lowdim_policy.DiffusionTransformerLowdimPolicy",
        "model": {
            "_target_": "diffusion_policy.model.diffusion.transformer_for_diffusion.TransformerForDiffusion",
            "input_dim": "${eval: ${task.action_dim} if ${obs_as_cond} else ${task.obs_dim} + ${task.action_dim}}",
            "output_dim": "${policy.model.input_dim}",
            "horizon": "${horizon}",
            "n_obs_steps": "${n_obs_steps}",
            "cond_dim": "${eval: ${task.obs_dim} if ${obs_as_cond} else 0}",
            "n_layer": 2,
            "n_head": 2,
            "n_emb": 16,
            "p_drop_emb": 0.0,
            "p_drop_attn": 0.01,
            "causal_attn": True,
            "time_as_cond": True,
            "obs_as_cond": "${obs_as_cond}",
            "n_cond_layers": 0,
        },
        "noise_scheduler": CFG["policy"]["noise_scheduler"],
        "horizon": "${horizon}",
        "obs_dim": "${obs_dim}",
        "action_dim": "${action_dim}",
        "n_action_steps": "${n_action_steps}",
        "n_obs_steps": "${n_obs_steps}",
        "num_inference_steps": 100,
        "obs_as_cond": "${obs_as_cond}",
        "pred_action_steps_only": "${pred_action_steps_only}",
    },
}


def save(cfg, sd, name):
    payload = {
        "cfg": OmegaConf.create(cfg),
        "state_dicts": {"model": sd, "ema_model": sd},
        "pickles": {},
    }
    out = os.path.join(HERE, name)
    with open(out, "wb") as f:
        torch.save(payload, f, pickle_module=dill)
    print(f"{out}: {os.path.getsize(out)} bytes")


def main():
    save(CFG, load_file(os.path.join(HERE, "dp_policy.safetensors")), "dp_workspace.ckpt")
    dpt = {k: v for k, v in load_file(os.path.join(HERE, "..", "parity", "dpt_tiny.safetensors")).items()
           if not k.startswith("io.")}
    for key, dim in (("obs", 3), ("action", 2)):
        dpt[f"normalizer.params_dict.{key}.scale"] = torch.ones(dim)
        dpt[f"normalizer.params_dict.{key}.offset"] = torch.zeros(dim)
    save(DPT_CFG, dpt, "dpt_workspace.ckpt")


if __name__ == "__main__":
    main()
