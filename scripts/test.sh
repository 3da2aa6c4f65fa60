#!/usr/bin/env bash
# The test command: set-up (idempotent, cached), then every test of the workspace,
# the conformance suites and the example plugin's tests, and the qwen-local
# engine tests (scripts/qwen-engine.sh).
# Extra arguments go to `cargo test` (e.g. `scripts/test.sh -p vadf-api`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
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
  # The qwen-local engine (mistral.rs, patched) in a target dir of its own:
  # the tiny-model tests, `vadf plugins` and `vadf hvts plan` with it.
  bash scripts/qwen-engine.sh || status=$?
  exit "$status"
else
  cargo test "$@"
fi
