"""Shared fixtures of the `vadf` package's tests (run by scripts/test.sh
after scripts/python-package.sh installed the package)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "examples" / "configs"

torch.set_num_threads(1)


def vadf_binary() -> Path:
    """The `vadf` binary scripts/test.sh built (debug profile)."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    exe = target / "debug" / "vadf"
    if not exe.is_file():
        pytest.fail(f"{exe} is missing: run scripts/test.sh (it builds the binary first)")
    return exe


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    """A demo-config policy trained for a few steps by the `vadf` binary."""
    run = tmp_path_factory.mktemp("train")
    subprocess.run(
        [
            str(vadf_binary()), "train", str(CONFIGS / "demo.toml"), "--run-dir", str(run), "-q",
            "--set", "train.steps=4", "--set", "train.batch_size=16", "--set", "train.val_every=4",
            "--set", "train.warmup_steps=1", "--set", "dataset.episodes=6",
            "--set", "train.timestep_sampler.warmup_steps=1",
        ],
        check=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    return run / "checkpoints" / "last"


@pytest.fixture(scope="session")
def reference_py() -> str:
    """The PYTHONPATH of the pinned reference packages (lerobot 0.4.4 beside
    torch 2.13, scripts/reference-py.sh: installed once, cached)."""
    out = subprocess.run(["bash", str(ROOT / "scripts" / "reference-py.sh")], check=True, capture_output=True, text=True)
    return out.stdout.strip().splitlines()[-1]


def run_python(args, pythonpath=None, timeout=600) -> str:
    """Runs the venv's python with `args`; returns its stdout (fails with its stderr)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)
    if r.returncode != 0:
        pytest.fail(f"{args} exited {r.returncode}:\n{r.stdout}\n{r.stderr}")
    return r.stdout
