#!/usr/bin/env bash
# The test command: set-up (idempotent, cached), then every test of the workspace,
# the conformance suites and the example plugin's tests, the Python package's
# tests (scripts/python-package.sh builds it), the video decoding
# tests (scripts/video-deps.sh installs ffmpeg's libraries), the qwen-local
# engine tests (scripts/qwen-engine.sh), and a 30 s smoke of every fuzz
# target where the fuzz build is cached (scripts/fuzz.sh).
# Extra arguments go to `cargo test` (e.g. `scripts/test.sh -p vadf-api`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
# The test packages, on top of the demo's set-up (env.sh: torch, numpy, safetensors).
bash scripts/pip-requirements.sh scripts/requirements-test.txt
# Tests run in parallel threads; one libtorch thread each avoids oversubscribing the cores.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
echo "test: rustc $(rustc --version | cut -d' ' -f2), torch $(python3 -c 'import torch; print(torch.__version__)'), target dir $CARGO_TARGET_DIR" >&2
if [ $# -eq 0 ]; then
  status=0
  cargo test --workspace --no-fail-fast || status=$?
  # The conformance suites against toy plugins (feature-gated), and the
  # out-of-tree example plugin's own tests (its suite run).
  cargo test -p vadf-api --features testing --no-fail-fast || status=$?
  cargo test --manifest-path examples/plugin-mlp-denoiser/Cargo.toml || status=$?
  # The `vadf` Python package (python/): built into the venv by maturin,
  # then its pytest suite (the bindings, the gymnasium envs, the examples
  # under examples/python/, LeRobot's DiffusionPolicy with vadf.aln).
  { bash scripts/python-package.sh && python3 -m pytest -q python/tests; } || status=$?
  # LeRobot's mp4 cameras (feature `video`): ffmpeg's libraries from Debian's
  # packages, then the data crate's tests with the decoder built in.
  { bash scripts/video-deps.sh && cargo test -p vadf-data --features video --no-fail-fast; } || status=$?
  # The qwen-local engine (mistral.rs, patched) in a target dir of its own:
  # the tiny-model tests, `vadf plugins` and `vadf hvts plan` with it.
  bash scripts/qwen-engine.sh || status=$?
  # The fuzz targets, 30 s each, where their nightly build is cached: built
  # from nothing it takes about 20 minutes on 2 cores, more than a bare CI
  # machine can add (fuzz/README.md). Said, never skipped silently.
  if [ -x "$HOME/.cache/vadf-rs/fuzz-target/x86_64-unknown-linux-gnu/release/composition" ]; then
    bash scripts/fuzz.sh --smoke 30 || status=$?
  else
    echo "test: fuzz smoke NOT run: no cached fuzz build on this machine (scripts/fuzz.sh --smoke 30 builds it, ~20 min, then runs each target 30 s)" >&2
  fi
  exit "$status"
else
  cargo test "$@"
fi
