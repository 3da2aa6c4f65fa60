#!/usr/bin/env python3
"""Writes the small dataset fixtures of vadf-data with the real Python packages.

- Diffusion Policy ReplayBuffer layout (zarr 2.x + numcodecs blosc, as DP's
  `ReplayBuffer` writes it): `data/{action,state,keypoint,img}`, `meta/episode_ends`,
  as a directory store and as a `.zarr.zip` (zarr.ZipStore), plus two broken stores
  (inconsistent episode_ends, wrong dtypes).
- LeRobot v2.1 (`data/chunk-000/episode_XXXXXX.parquet`, `meta/info.json`,
  `meta/episodes.jsonl`, `meta/tasks.jsonl`) and v3.0 (`data/chunk-000/file-XXX.parquet`
  with several episodes per file, `meta/episodes/chunk-000/file-000.parquet`,
  `meta/tasks.parquet`) with LeRobot's column names and Arrow types.
- `expected.json`: every value written, for the Rust tests to compare against.

Usage: python3 tools/make_data_fixtures.py [OUT_DIR]   (default tests/fixtures/data)
Needs zarr==2.18.*, numcodecs and pyarrow (scripts/requirements.txt, requirements-tools.txt).
"""
import json
import os
import shutil
import sys

import numcodecs
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
    os.path.dirname(__file__), "..", "tests", "fixtures", "data")
OUT = os.path.abspath(OUT)
rng = np.random.default_rng(20240613)

# ---------------------------------------------------------------- zarr (DP) ----
EP_LENS = [5, 7, 4]
N = sum(EP_LENS)
episode_ends = np.cumsum(EP_LENS).astype(np.int64)
action = rng.uniform(0, 512, size=(N, 2)).astype(np.float32)
state = rng.uniform(0, 512, size=(N, 5)).astype(np.float32)
keypoint = rng.uniform(0, 512, size=(N, 9, 2)).astype(np.float32)
# DP's pusht_cchi_v7_replay.zarr stores img as float32 in [0, 255], [T, 96, 96, 3]; 6x4 here.
img = rng.integers(0, 256, size=(N, 6, 4, 3)).astype(np.float32)

LZ4 = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
ZSTD = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
ZSTD_BIT = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)


def write_replay(root, ends=episode_ends, action_arr=action, ends_dtype=None):
    data = root.require_group("data")
    meta = root.require_group("meta")
    # Chunks smaller than the arrays (with a partial last chunk) so chunk
    # assembly is exercised; compressors as DP/numcodecs use them.
    data.array("action", action_arr, chunks=(6, action_arr.shape[1]), compressor=LZ4)
    data.array("state", state, chunks=(6, 5), compressor=LZ4)
    data.array("keypoint", keypoint, chunks=(8, 9, 2), compressor=ZSTD)
    data.array("img", img, chunks=(4, 6, 4, 3), compressor=ZSTD_BIT)
    e = ends if ends_dtype is None else ends.astype(ends_dtype)
    meta.array("episode_ends", e, chunks=(len(e),), compressor=None)


def fresh(path):
    if os.path.isdir(path):
        shutil.rmtree(path)
    elif os.path.exists(path):
        os.remove(path)


os.makedirs(OUT, exist_ok=True)
p = os.path.join(OUT, "replay.zarr")
fresh(p)
write_replay(zarr.open_group(zarr.DirectoryStore(p), mode="w"))

p = os.path.join(OUT, "replay.zarr.zip")
fresh(p)
store = zarr.ZipStore(p, mode="w")
write_replay(zarr.group(store=store))
store.close()

p = os.path.join(OUT, "bad_ends.zarr")
fresh(p)
bad = episode_ends.copy()
bad[-1] += 3  # claims 19 steps, data has 16
write_replay(zarr.open_group(zarr.DirectoryStore(p), mode="w"), ends=bad)

p = os.path.join(OUT, "bad_dtypes.zarr")
fresh(p)
write_replay(
    zarr.open_group(zarr.DirectoryStore(p), mode="w"),
    action_arr=(action > 256).astype(bool),  # bool actions: not numeric data
    ends_dtype=np.float64,  # episode_ends must be integers
)

# ---------------------------------------------------------------- LeRobot ------
FPS = 10
LR_LENS = [4, 6, 3]
LR_N = sum(LR_LENS)
lr_state = rng.normal(size=(LR_N, 2)).astype(np.float32)
lr_env = rng.normal(size=(LR_N, 4)).astype(np.float32)
lr_action = rng.normal(size=(LR_N, 2)).astype(np.float32)
ep_index = np.concatenate([np.full(l, i, dtype=np.int64) for i, l in enumerate(LR_LENS)])
frame_index = np.concatenate([np.arange(l, dtype=np.int64) for l in LR_LENS])
timestamp = (frame_index / FPS).astype(np.float32)
index = np.arange(LR_N, dtype=np.int64)
task_index = np.zeros(LR_N, dtype=np.int64)
TASK = "Push the T-shaped block onto the T-shaped target."

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [2], "names": {"motors": ["x", "y"]}},
    "observation.environment_state": {"dtype": "float32", "shape": [4], "names": None},
    "action": {"dtype": "float32", "shape": [2], "names": {"motors": ["x", "y"]}},
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def frames_table(rows):
    """The frame table as LeRobot (HF datasets) stores it: Sequence(length=n) of
    float32 is an Arrow fixed_size_list<float32>[n]; scalars are plain columns."""
    def fsl(a):
        return pa.FixedSizeListArray.from_arrays(pa.array(a[rows].reshape(-1), pa.float32()), a.shape[1])
    return pa.table({
        "observation.state": fsl(lr_state),
        "observation.environment_state": fsl(lr_env),
        "action": fsl(lr_action),
        "timestamp": pa.array(timestamp[rows], pa.float32()),
        "frame_index": pa.array(frame_index[rows], pa.int64()),
        "episode_index": pa.array(ep_index[rows], pa.int64()),
        "index": pa.array(index[rows], pa.int64()),
        "task_index": pa.array(task_index[rows], pa.int64()),
    })


def ep_rows(i):
    start = sum(LR_LENS[:i])
    return np.arange(start, start + LR_LENS[i])


def write_json(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=4, ensure_ascii=False)


# v2.1: one parquet file per episode, episodes.jsonl.
root = os.path.join(OUT, "lerobot_v21")
fresh(root)
for i in range(len(LR_LENS)):
    path = os.path.join(root, f"data/chunk-{0:03d}/episode_{i:06d}.parquet")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pq.write_table(frames_table(ep_rows(i)), path)
write_json(os.path.join(root, "meta/info.json"), {
    "codebase_version": "v2.1",
    "robot_type": None,
    "total_episodes": len(LR_LENS),
    "total_frames": LR_N,
    "total_tasks": 1,
    "total_videos": 0,
    "total_chunks": 1,
    "chunks_size": 1000,
    "fps": FPS,
    "splits": {"train": f"0:{len(LR_LENS)}"},
    "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
    "video_path": None,
    "features": FEATURES,
})
with open(os.path.join(root, "meta/episodes.jsonl"), "w") as f:
    for i, l in enumerate(LR_LENS):
        f.write(json.dumps({"episode_index": i, "tasks": [TASK], "length": l}) + "\n")
with open(os.path.join(root, "meta/tasks.jsonl"), "w") as f:
    f.write(json.dumps({"task_index": 0, "task": TASK}) + "\n")

# v3.0: several episodes per data file; episode metadata in parquet.
root = os.path.join(OUT, "lerobot_v30")
fresh(root)
files = [[0, 1], [2]]  # file-000 holds episodes 0 and 1, file-001 episode 2
ep_meta = {k: [] for k in ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                           "dataset_from_index", "dataset_to_index",
                           "meta/episodes/chunk_index", "meta/episodes/file_index"]}
for fi, eps in enumerate(files):
    rows = np.concatenate([ep_rows(i) for i in eps])
    path = os.path.join(root, f"data/chunk-{0:03d}/file-{fi:03d}.parquet")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pq.write_table(frames_table(rows), path)
    for i in eps:
        r = ep_rows(i)
        ep_meta["episode_index"].append(i)
        ep_meta["tasks"].append([TASK])
        ep_meta["length"].append(LR_LENS[i])
        ep_meta["data/chunk_index"].append(0)
        ep_meta["data/file_index"].append(fi)
        ep_meta["dataset_from_index"].append(int(r[0]))
        ep_meta["dataset_to_index"].append(int(r[-1]) + 1)
        ep_meta["meta/episodes/chunk_index"].append(0)
        ep_meta["meta/episodes/file_index"].append(0)
path = os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")
os.makedirs(os.path.dirname(path), exist_ok=True)
pq.write_table(pa.table({
    k: (pa.array(v, pa.list_(pa.string())) if k == "tasks" else pa.array(v, pa.int64()))
    for k, v in ep_meta.items()
}), path)
pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "__index_level_0__": pa.array([TASK])}),
               os.path.join(root, "meta/tasks.parquet"))
write_json(os.path.join(root, "meta/info.json"), {
    "codebase_version": "v3.0",
    "robot_type": None,
    "total_episodes": len(LR_LENS),
    "total_frames": LR_N,
    "total_tasks": 1,
    "chunks_size": 1000,
    "data_files_size_in_mb": 100,
    "video_files_size_in_mb": 500,
    "fps": FPS,
    "splits": {"train": f"0:{len(LR_LENS)}"},
    "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "video_path": None,
    "features": FEATURES,
})


# ---------------------------------------------------------------- expected -----
def lst(a):
    return a.astype(np.float64).tolist()


write_json(os.path.join(OUT, "expected.json"), {
    "zarr": {
        "episode_ends": episode_ends.tolist(),
        "action": lst(action),
        "state": lst(state),
        "keypoint": lst(keypoint),
        "img": lst(img),
        "img_shape": list(img.shape),
    },
    "lerobot": {
        "lengths": LR_LENS,
        "observation.state": lst(lr_state),
        "observation.environment_state": lst(lr_env),
        "action": lst(lr_action),
    },
    "versions": {"zarr": zarr.__version__, "numcodecs": numcodecs.__version__, "pyarrow": pa.__version__},
})
print(f"fixtures written to {OUT}")
