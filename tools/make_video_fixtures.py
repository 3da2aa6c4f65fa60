"""Writes the mp4-backed LeRobot datasets the `video` feature of vadf-data is tested on.

- `tests/fixtures/data/lerobot_video_v30`: written by LeRobot 0.4.4 itself
  (`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`): two
  episodes (6 and 8 frames, 10 fps) in one AV1 mp4 (LeRobot's default encoder
  settings: libsvtav1, yuv420p, g=2, crf=30), the episodes' `from_timestamp`
  in `meta/episodes/`.
- `tests/fixtures/data/lerobot_video_v21`: the v2.1 layout of the same frames:
  one mp4 per episode made by LeRobot's own `encode_video_frames` (what v2.1
  LeRobot used), `videos/chunk-000/<key>/episode_XXXXXX.mp4`, the data rows
  LeRobot wrote for v3.0 split per episode, `meta/episodes.jsonl`.

Each dataset holds `reference_frames.u8` (+ `.json`: shape, what decoded it):
the frame LeRobot's pyav reading picks for every row (the episode's
`from_timestamp` + the row's `timestamp`, the nearest frame within 1e-4 s),
decoded by PyAV, as uint8 HWC: what the Rust reader is compared against. Frame `t` of episode `e` shows
a bar `8 (t + 1)` pixels wide and a green level `40 e`, so a wrong frame is
visibly wrong.

Run (LeRobot next to torch 2.13, scripts/reference-py.sh; writing a dataset
also needs LeRobot's pinned `datasets`/`av`/`huggingface_hub`, installed by
`scripts/reference-py.sh --datasets`):
    PYTHONPATH=$(bash scripts/reference-py.sh --datasets) .venv/bin/python tools/make_video_fixtures.py
"""

import json
import os
import shutil
import tempfile
from pathlib import Path

import av
import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import encode_video_frames

ROOT = Path(__file__).resolve().parent.parent / "tests/fixtures/data"
KEY = "observation.images.top"
H, W, FPS = 48, 64, 10
LENGTHS = [6, 8]
DECODED_BY = f"PyAV {av.__version__}: LeRobot 0.4.4's pyav reading (tools/make_video_fixtures.py decode), tolerance 1e-4 s"


def frame(ep, t):
    img = np.zeros((H, W, 3), np.uint8)
    img[:, : 8 * (t + 1), 0] = 200
    img[:, :, 1] = 40 * ep
    img[H // 2 :, :, 2] = 120
    return img


def decode(video, timestamps, tolerance_s=1e-4):
    """LeRobot's pyav reading (`decode_video_frames_torchvision`, backend "pyav") with PyAV
    itself: torchvision 0.28 no longer has the `VideoReader` LeRobot 0.4.4 calls. Seek to
    the key frame before the first timestamp, decode up to the last, the frame nearest
    each timestamp, refused past the tolerance; `to_ndarray(format="rgb24")` as
    torchvision's pyav backend converts."""
    with av.open(str(video)) as c:
        stream = c.streams.video[0]
        c.seek(int(min(timestamps) / stream.time_base), stream=stream, any_frame=False, backward=True)
        loaded, loaded_ts = [], []
        for f in c.decode(stream):
            loaded.append(f.to_ndarray(format="rgb24"))
            loaded_ts.append(float(f.pts * stream.time_base))
            if loaded_ts[-1] >= max(timestamps):
                break
    out = []
    for ts in timestamps:
        d = np.abs(np.array(loaded_ts) - ts)
        assert d.min() < tolerance_s, (video, ts, loaded_ts)
        out.append(loaded[int(d.argmin())])
    return out


def write_reference(root, frames, decoded_by):
    arr = np.stack(frames)
    arr.tofile(root / "reference_frames.u8")
    with open(root / "reference_frames.json", "w") as f:
        json.dump(
            {
                "key": KEY,
                "shape": list(arr.shape),
                "decoded_by": decoded_by,
            },
            f,
            indent=2,
        )


def v30():
    root = ROOT / "lerobot_video_v30"
    shutil.rmtree(root, ignore_errors=True)
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        KEY: {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create(
        "local/video", fps=FPS, features=features, root=root, use_videos=True, image_writer_threads=0
    )
    for ep, n in enumerate(LENGTHS):
        for t in range(n):
            ds.add_frame(
                {
                    "observation.state": np.array([t, ep], np.float32),
                    "action": np.array([t, -t], np.float32),
                    KEY: frame(ep, t),
                    "task": "push the block",
                }
            )
        ds.save_episode()
    ds.finalize()
    video = next(root.glob(f"videos/{KEY}/chunk-*/file-*.mp4"))
    data = pq.read_table(next((root / "data").glob("chunk-*/file-*.parquet")))
    eps = pq.read_table(next((root / "meta/episodes").glob("chunk-*/file-*.parquet")))
    start = dict(zip(eps["episode_index"].to_pylist(), eps[f"videos/{KEY}/from_timestamp"].to_pylist()))
    ts = [start[e] + t for e, t in zip(data["episode_index"].to_pylist(), data["timestamp"].to_pylist())]
    write_reference(root, decode(video, ts), DECODED_BY)
    return root


def v21(src):
    root = ROOT / "lerobot_video_v21"
    shutil.rmtree(root, ignore_errors=True)
    (root / "meta").mkdir(parents=True)
    info = json.loads((src / "meta/info.json").read_text())
    info.update(
        codebase_version="v2.1",
        data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        total_chunks=1,
        total_videos=len(LENGTHS),
    )
    for k in ("data_files_size_in_mb", "video_files_size_in_mb"):
        info.pop(k, None)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    data = pq.read_table(next((src / "data").glob("chunk-*/file-*.parquet")))
    frames = []
    with open(root / "meta/episodes.jsonl", "w") as f:
        for ep, n in enumerate(LENGTHS):
            f.write(json.dumps({"episode_index": ep, "tasks": ["push the block"], "length": n}) + "\n")
            rows = data.filter(pc.equal(data["episode_index"], ep))
            out = root / f"data/chunk-000/episode_{ep:06d}.parquet"
            out.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(rows, out)
            with tempfile.TemporaryDirectory() as imgs:
                for t in range(n):
                    Image.fromarray(frame(ep, t)).save(os.path.join(imgs, f"frame-{t:06d}.png"))
                video = root / f"videos/chunk-000/{KEY}/episode_{ep:06d}.mp4"
                encode_video_frames(imgs, video, FPS, overwrite=True)
            frames += decode(video, rows["timestamp"].to_pylist())
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push the block"}) + "\n")
    write_reference(root, frames, DECODED_BY)


if __name__ == "__main__":
    v21(v30())
    print("wrote", ROOT / "lerobot_video_v30", "and", ROOT / "lerobot_video_v21")
