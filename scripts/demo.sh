#!/usr/bin/env bash
# The main job: `vadf demo` on the embedded simulator (set-up included).
# Extra arguments go to `vadf demo` (see `vadf demo --help`).
#
# It runs the binary of the dev profile, the profile `scripts/test.sh` builds
# (Cargo.toml: opt-level 1, dependencies 2; the numeric work is libtorch's,
# which is optimised either way), so the two commands share most artifacts
# (a few dependencies differ in features between the two and build apart).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
cargo build --bin vadf
exec "$CARGO_TARGET_DIR/debug/vadf" demo "$@"
