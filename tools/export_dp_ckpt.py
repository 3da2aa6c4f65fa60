#!/usr/bin/env python3
"""Writes the EMA state_dict of a Diffusion Policy checkpoint to safetensors,
the input of `vadf import dp --state-dict FILE.safetensors`.

    python3 tools/export_dp_ckpt.py latest.ckpt policy.safetensors [--weights ema|model] [--cfg-json cfg.json]

`vadf import dp --ckpt latest.ckpt` runs this script itself (the copy built
into the binary) and turns the `--cfg-json` output into a vadf config.

A DP workspace checkpoint (`torch.save` of {'cfg': OmegaConf config,
'state_dicts': {'model', 'ema_model', 'optimizer'}, 'pickles': {...}}, written
with `pickle_module=dill`) holds the policy under `state_dicts['ema_model']`
(what DP evaluates) and `state_dicts['model']`; their keys are
`model.*` (the U-Net), `normalizer.params_dict.<key>.{scale,offset,input_stats.*}`
and a few others (mask generator), exactly what `vadf import dp` reads.
A plain `state_dict` (a dict of tensors) is written as is.

Loading, without Diffusion Policy, hydra, omegaconf or dill installed:
1. `torch.load(weights_only=True)`: torch's own restricted unpickler; it
   works for a plain state_dict.
2. Else (the workspace payload pickles the OmegaConf `cfg`, whose classes
   weights_only refuses): a restricted unpickler that resolves only torch's
   tensor-rebuild machinery, `collections` and plain builtin containers; any
   other class (OmegaConf's, DP's) becomes an inert placeholder whose state
   is kept as data and never executed. The tensors load exactly; `cfg`
   (an OmegaConf DictConfig) survives as the placeholders' pickled state,
   from which `--cfg-json` rebuilds the plain config: each node's
   `_content` / `_val`, with whole-value interpolations (`${horizon}`)
   resolved against the root; others (`${eval:...}`) stay strings.
   This narrows what unpickling can do but is no sandbox for hostile files:
   only export checkpoints you trust.
"""
import argparse
import json
import pickle
import sys
import types

import torch
from safetensors.torch import save_file

SAFE_BUILTINS = {"dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str",
                 "bytes", "bytearray", "bool", "slice", "NoneType"}


class Placeholder:
    """Stands in for a class the restricted unpickler will not import."""

    def __init__(self, *args, **kwargs):
        self._args, self._kwargs = args, kwargs

    def __setstate__(self, state):
        self._state = state

    def __call__(self, *args, **kwargs):  # a pickled function used as a factory
        return Placeholder(*args, **kwargs)


class RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "torch" or module.startswith("torch.") or module == "collections" \
                or (module == "builtins" and name in SAFE_BUILTINS) or module == "_codecs":
            return super().find_class(module, name)
        return type(name, (Placeholder,), {"__module__": f"placeholder.{module}"})


restricted = types.ModuleType("restricted_pickle")
restricted.Unpickler = RestrictedUnpickler
restricted.load = lambda f, **kw: RestrictedUnpickler(f, **kw).load()
restricted.__name__ = "restricted_pickle"


def load(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=True), "torch.load(weights_only=True)"
    except Exception as e:  # noqa: BLE001 (any refusal: fall back to the restricted unpickler)
        first = e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False, pickle_module=restricted)
        return obj, "restricted unpickler (non-torch classes as placeholders)"
    except Exception as e:  # noqa: BLE001
        sys.exit(f"cannot load {path}: weights_only load failed ({first}); restricted load failed ({e})")


def plain(x):
    """The data of an OmegaConf node kept by the restricted unpickler."""
    if isinstance(x, Placeholder):
        st = getattr(x, "_state", None)
        if isinstance(st, tuple) and st and isinstance(st[0], dict):
            st = st[0]
        if isinstance(st, dict) and "_content" in st:
            return plain(st["_content"])
        if isinstance(st, dict) and "_val" in st:
            return plain(st["_val"])
        return None
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if x is None or isinstance(x, (str, int, float, bool)):
        return x
    return repr(x)


def resolve(node, root, depth=0):
    """Resolves whole-value `${a.b}` interpolations against `root`."""
    if isinstance(node, dict):
        return {k: resolve(v, root, depth) for k, v in node.items()}
    if isinstance(node, list):
        return [resolve(v, root, depth) for v in node]
    if isinstance(node, str) and node.startswith("${") and node.endswith("}") and depth < 16 \
            and ":" not in node and node.count("${") == 1:
        cur = root
        for part in node[2:-1].split("."):
            if not isinstance(cur, dict) or part not in cur:
                return node
            cur = cur[part]
        return resolve(cur, root, depth + 1)
    return node


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("out")
    ap.add_argument("--weights", choices=["ema", "model"], default="ema",
                    help="which state_dict of a workspace checkpoint (default: ema, as DP evaluates)")
    ap.add_argument("--cfg-json", help="also write the checkpoint's hydra config here, as plain JSON")
    a = ap.parse_args()
    obj, how = load(a.ckpt)
    if a.cfg_json:
        cfg = plain(obj.get("cfg")) if isinstance(obj, dict) else None
        if not isinstance(cfg, dict):
            sys.exit(f"{a.ckpt}: holds no hydra config ('cfg'); it is not a DP workspace checkpoint: "
                     "export its state_dict and give `vadf import dp --state-dict` a vadf config")
        with open(a.cfg_json, "w") as f:
            json.dump(resolve(cfg, cfg), f, indent=1)
    if isinstance(obj, dict) and "state_dicts" in obj:
        sds = obj["state_dicts"]
        key = "ema_model" if a.weights == "ema" else "model"
        if key not in sds:
            sys.exit(f"{a.ckpt}: state_dicts has no '{key}' (has: {', '.join(sds)}); "
                     f"trained without EMA? use --weights model")
        sd = sds[key]
        what = f"state_dicts['{key}']"
    elif isinstance(obj, dict) and obj and all(torch.is_tensor(v) for v in obj.values()):
        sd, what = obj, "plain state_dict"
    else:
        sys.exit(f"{a.ckpt}: neither a DP workspace checkpoint (no 'state_dicts') nor a dict of tensors")
    tensors = {k: v.detach().contiguous().clone() for k, v in sd.items() if torch.is_tensor(v)}
    skipped = [k for k, v in sd.items() if not torch.is_tensor(v)]
    if not any(k.startswith("model.") for k in tensors):
        print("warning: no `model.*` tensors; `vadf import dp` expects a DP policy state_dict",
              file=sys.stderr)
    save_file(tensors, a.out)
    print(f"{a.out}: {len(tensors)} tensors from {what}, loaded with {how}"
          + (f"; skipped non-tensors {skipped}" if skipped else ""))


if __name__ == "__main__":
    main()
