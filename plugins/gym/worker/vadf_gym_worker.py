#!/usr/bin/env python3
"""vadf-gym worker: runs one gymnasium env and answers JSON-lines requests on stdin.

Protocol (version 1), one JSON object per line each way:
  -> {"cmd": "hello"}
  <- {"ok": {"protocol": 1, "python": "3.11.7", "gymnasium": "1.4.0", "numpy": "..."}}
  -> {"cmd": "make", "env_id": "...", "kwargs": {...}, "imports": ["pkg"], "obs_keys": ["a", "b"] | null,
      "render": false}
  <- {"ok": {"obs_dim": 18, "obs_keys": [...], "action_dim": 2, "action_low": [...], "action_high": [...],
             "max_episode_steps": 300 | null, "render_fps": 10 | null}}
  -> {"cmd": "reset", "seed": 42}
  <- {"ok": {"obs": [...], "info": {...}}}
  -> {"cmd": "step", "action": [...]}
  <- {"ok": {"obs": [...], "reward": 0.1, "terminated": false, "truncated": false, "info": {...}}}
  -> {"cmd": "render"}
  <- {"ok": {"width": W, "height": H, "rgb": "<base64 of H*W*3 bytes>"}}
  -> {"cmd": "close"}
  <- {"ok": {}}   and the worker exits.
Any failure answers {"error": "message", "traceback": "..."}; the worker keeps serving.
The worker exits on stdin EOF (its parent died or closed the pipe). With `--pdeathsig`
(Linux) it also asks the kernel to kill it when the thread that started it exits
(PR_SET_PDEATHSIG); that is opt-in because the kernel ties it to the spawning *thread*.
"""
import base64
import importlib
import json
import os
import platform
import signal
import sys
import traceback

PROTOCOL = 1

# The protocol owns the original stdout; anything the env prints goes to stderr.
_proto = os.fdopen(os.dup(1), "w", buffering=1)
os.dup2(2, 1)
sys.stdout = sys.stderr


def _die_with_parent():
    if "--pdeathsig" not in sys.argv[1:] or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() == 1:  # parent already gone
            os._exit(1)
    except Exception:  # best effort; stdin EOF still ends us
        pass


_die_with_parent()

import numpy as np  # noqa: E402


def jsonable(x):
    """numpy and nested containers to plain JSON values (non-finite floats become null)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if x is None or isinstance(x, str):
        return x
    return repr(x)


class Worker:
    def __init__(self):
        self.env = None
        self.obs_keys = None
        self.render_enabled = False

    def hello(self, req):
        import gymnasium

        return {
            "protocol": PROTOCOL,
            "python": platform.python_version(),
            "gymnasium": gymnasium.__version__,
            "numpy": np.__version__,
            "pid": os.getpid(),
        }

    def make(self, req):
        import gymnasium as gym
        from gymnasium import spaces

        env_id = req["env_id"]
        imports = req.get("imports")
        if imports is None:
            # gymnasium ids "namespace/Name-vN": the namespace is usually the package that registers it.
            ns = env_id.split("/")[0] if "/" in env_id else None
            imports = []
            if ns is not None:
                try:
                    importlib.import_module(ns)
                except ImportError:
                    pass
        for m in imports:
            importlib.import_module(m)
        kwargs = dict(req.get("kwargs") or {})
        self.render_enabled = bool(req.get("render"))
        if self.render_enabled:
            kwargs.setdefault("render_mode", "rgb_array")
        self.env = gym.make(env_id, **kwargs)
        space = self.env.observation_space
        want = req.get("obs_keys")
        if isinstance(space, spaces.Dict):
            keys = list(space.spaces.keys())
            if want is None:
                want = keys
            missing = [k for k in want if k not in keys]
            if missing:
                raise KeyError(f"observation keys {missing} not in the env's Dict observation; it has {keys}")
            for k in want:
                if not isinstance(space.spaces[k], spaces.Box):
                    raise TypeError(f"observation key {k!r} is {space.spaces[k]}, need a Box")
            self.obs_keys = list(want)
            obs_dim = int(sum(int(np.prod(space.spaces[k].shape)) for k in want))
        elif isinstance(space, spaces.Box):
            if want:
                raise KeyError(f"obs_keys {want} given, but the observation is a Box {space.shape}, not a Dict")
            self.obs_keys = None
            obs_dim = int(np.prod(space.shape))
        else:
            raise TypeError(f"observation space {space} is neither Box nor Dict of Boxes")
        act = self.env.action_space
        if not isinstance(act, spaces.Box):
            raise TypeError(f"action space {act} is not a Box (continuous actions needed)")
        spec = self.env.spec
        return {
            "obs_dim": obs_dim,
            "obs_keys": self.obs_keys,
            "action_dim": int(np.prod(act.shape)),
            "action_low": jsonable(np.broadcast_to(act.low, act.shape).reshape(-1)),
            "action_high": jsonable(np.broadcast_to(act.high, act.shape).reshape(-1)),
            "max_episode_steps": getattr(spec, "max_episode_steps", None),
            "render_fps": jsonable(self.env.metadata.get("render_fps")),
        }

    def flat(self, obs):
        if self.obs_keys is None:
            return jsonable(np.asarray(obs, dtype=np.float64).reshape(-1))
        return jsonable(np.concatenate([np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in self.obs_keys]))

    def need_env(self):
        if self.env is None:
            raise RuntimeError("no env: send `make` first")

    def reset(self, req):
        self.need_env()
        seed = req.get("seed")
        obs, info = self.env.reset(seed=None if seed is None else int(seed))
        return {"obs": self.flat(obs), "info": jsonable(info)}

    def step(self, req):
        self.need_env()
        space = self.env.action_space
        action = np.asarray(req["action"], dtype=space.dtype).reshape(space.shape)
        obs, reward, terminated, truncated, info = self.env.step(action)
        return {
            "obs": self.flat(obs),
            "reward": float(reward),
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "info": jsonable(info),
        }

    def render(self, req):
        self.need_env()
        if not self.render_enabled:
            raise RuntimeError("rendering is off: set render = true in the robot config")
        frame = self.env.render()
        if frame is None:
            raise RuntimeError("env.render() returned None (render_mode must be rgb_array)")
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] not in (3, 4):
            raise ValueError(f"render() gave shape {frame.shape}, expected [H, W, 3]")
        frame = np.ascontiguousarray(frame[:, :, :3]).astype(np.uint8)
        h, w, _ = frame.shape
        return {"width": int(w), "height": int(h), "rgb": base64.b64encode(frame.tobytes()).decode("ascii")}

    def close(self, req):
        if self.env is not None:
            self.env.close()
            self.env = None
        return {}


def main():
    w = Worker()
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        cmd = None
        try:
            req = json.loads(line)
            cmd = req.get("cmd")
            handler = getattr(w, cmd, None) if cmd in ("hello", "make", "reset", "step", "render", "close") else None
            if handler is None:
                raise ValueError(f"unknown command {cmd!r}")
            resp = {"ok": handler(req)}
        except BaseException as e:  # noqa: BLE001 - every failure goes back as a message
            if isinstance(e, KeyboardInterrupt):
                raise
            resp = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
        _proto.write(json.dumps(resp) + "\n")
        _proto.flush()
        if cmd == "close":
            break


if __name__ == "__main__":
    main()
