#!/usr/bin/env bash
# The main job: `vadf demo` on the embedded simulator (set-up included).
# Extra arguments go to `vadf demo` (see `vadf demo --help`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
cargo build --release --bin vadf
exec "$CARGO_TARGET_DIR/release/vadf" demo "$@"
