#!/usr/bin/env python3
"""Writes the fuzz targets' seed inputs into fuzz/seeds/<target>/ (committed).

Seeds are real inputs: the repository's example configs, its data fixtures
(written by tools/make_data_fixtures.py with the reference packages), the
VLM replies of the hvts tests, and transcripts of the two real peers, the
gym worker (gym_pusht/PushT-v0) and the ARX5 sidecar (sim backend), captured
here by driving them over their own protocols. Run with the project venv:
    source scripts/env.sh && python3 fuzz/make_seeds.py
"""
import json
import os
import pathlib
import re
import secrets
import socket
import struct
import subprocess
import sys
import tempfile

root = pathlib.Path(__file__).resolve().parent.parent
out = root / "fuzz" / "seeds"
data = root / "tests" / "fixtures" / "data"


def put(target, name, blob):
    d = out / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(blob if isinstance(blob, bytes) else blob.encode())


def files_of(src):
    # The same order as vadf_fuzz::Tree: relative paths, sorted.
    return sorted(str(p.relative_to(src)) for p in src.rglob("*") if p.is_file())


def entry(index, body):
    body = body[:0xFFFF]
    return bytes([index]) + struct.pack("<H", len(body)) + body


def overlay_seeds(target, src, prefix=b""):
    put(target, f"{src.name}-as-is", prefix)
    for i, rel in enumerate(files_of(src)):
        put(target, f"{src.name}-{i:02}", prefix + entry(i, (src / rel).read_bytes()))


# composition: every example config.
for cfg in sorted((root / "examples" / "configs").glob("*.toml")):
    put("composition", cfg.stem, cfg.read_bytes())

# zarr_store / zarr_zip / lerobot: the data fixtures.
overlay_seeds("zarr_store", data / "replay.zarr")
put("zarr_zip", "replay.zarr.zip", (data / "replay.zarr.zip").read_bytes())
overlay_seeds("lerobot", data / "lerobot_v21", b"\x00")
overlay_seeds("lerobot", data / "lerobot_v30", b"\x01")

# safetensors: the small real files of the fixtures (written by the
# safetensors package), and one checkpoint written by `vadf train` when a
# run folder is given (VADF_SEED_CHECKPOINT=runs/x/checkpoints/last).
put("safetensors", "io", (root / "tests" / "fixtures" / "torchscript" / "io.safetensors").read_bytes())
put("safetensors", "dpt_tiny", (root / "tests" / "fixtures" / "parity" / "dpt_tiny.safetensors").read_bytes())
ck = os.environ.get("VADF_SEED_CHECKPOINT")
if ck:
    for f in sorted(pathlib.Path(ck).glob("*.safetensors")):
        if f.stat().st_size <= 64 << 10:
            put("safetensors", "vadf-" + f.stem, f.read_bytes())

# vlm_reply: K byte, then the replies of plugins/hvts/tests/vlm_double.rs, NUL-separated.
src = (root / "plugins" / "hvts" / "tests" / "vlm_double.rs").read_text()
consts = dict(re.findall(r'const (\w+): &str = "((?:[^"\\]|\\.)*)";', src))
unescape = lambda s: json.loads('"' + s + '"')
stages, budgets = unescape(consts["STAGES_OK"]), unescape(consts["BUDGETS_MESSY"])
belief = "grasp_cube: 0.7\nreach_cube: 0.3"
put("vlm_reply", "k5-ok", b"\x03" + "\0".join([stages, budgets, belief]).encode())
put("vlm_reply", "k4-retry", b"\x02" + "\0".join([unescape(consts["STAGES_FOUR"]), stages, budgets, belief]).encode())
put("vlm_reply", "k5-json-belief", b"\x03" + "\0".join([stages, budgets, '{"reach_cube": 0.6, "grasp_cube": 0.4}']).encode())


# peer_lines: what the real peers answer.
def gym_transcript():
    worker = root / "plugins" / "gym" / "worker" / "vadf_gym_worker.py"
    reqs = [
        {"cmd": "hello"},
        {"cmd": "make", "env_id": "gym_pusht/PushT-v0", "kwargs": {"render_mode": "rgb_array", "visualization_width": 8, "visualization_height": 8},
         "imports": None, "obs_keys": None, "render": True},
        {"cmd": "reset", "seed": 1},
        {"cmd": "step", "action": [250.0, 250.0]},
        {"cmd": "render"},
        {"cmd": "step", "action": [1e9, -1e9, 3.0]},
        {"cmd": "close"},
    ]
    p = subprocess.run([sys.executable, "-u", str(worker)], input="".join(json.dumps(r) + "\n" for r in reqs),
                       capture_output=True, text=True, timeout=120)
    return p.stdout


def sidecar_transcript():
    sidecar = root / "plugins" / "arx5" / "sidecar" / "arx5_sidecar.py"
    token = secrets.token_hex(16)
    lock_dir = tempfile.mkdtemp()  # the sidecar's per-interface lock
    p = subprocess.Popen([sys.executable, "-u", str(sidecar), "--backend", "sim", "--can", "fuzzseed0", "--lock-dir", str(lock_dir)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    p.stdin.write(token + "\n")
    p.stdin.flush()
    port = None  # until the sidecar says it listens
    for line in p.stdout:
        m = re.search(r"VADF_ARX5_READY port=(\d+)", line)
        if m:
            port = int(m.group(1))
            break
    lines = []
    with socket.create_connection(("127.0.0.1", port)) as s:
        f = s.makefile("rw")
        for i, req in enumerate([
            {"op": "hello", "protocol": 2, "token": token, "role": "control", "client": "make_seeds"},
            {"op": "get_state"},
            {"op": "joint_cmd", "joint_pos": [0.1] * 6},
            {"op": "get_state"},
            {"op": "joint_cmd", "joint_pos": [float("nan")] * 6},
            {"op": "stop"},
        ]):
            req["id"] = i
            f.write(json.dumps(req) + "\n")
            f.flush()
            lines.append(f.readline())
    try:
        p.wait(timeout=30)
    finally:
        p.kill()
    return "".join(lines)


gym = gym_transcript()
side = sidecar_transcript()
put("peer_lines", "gym-pusht", gym)
put("peer_lines", "arx5-sim", side)
put("peer_lines", "both", side + gym)
print(f"seeds written under {out}")
