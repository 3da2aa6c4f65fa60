#!/usr/bin/env bash
# The test command: set-up (idempotent, cached), then every test of the workspace.
# Extra arguments go to `cargo test` (e.g. `scripts/test.sh -p vadf-api`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
# Tests run in parallel threads; one libtorch thread each avoids oversubscribing the cores.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
echo "test: rustc $(rustc --version | cut -d' ' -f2), torch $(python3 -c 'import torch; print(torch.__version__)'), target dir $CARGO_TARGET_DIR" >&2
if [ $# -eq 0 ]; then
  cargo test --workspace --no-fail-fast
else
  cargo test "$@"
fi
