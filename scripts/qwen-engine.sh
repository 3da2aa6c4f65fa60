#!/usr/bin/env bash
# Cargo for anything built with vadf-qwen-local's `engine` (the root
# `qwen-local` feature): mistral.rs 0.8.1 with our fixes to its Qwen2-VL /
# Qwen2.5-VL decoding (the crates.io source fails every decode step,
# mistral.rs#1786; see vlm-providers/qwen-local/README.md), the fast
# dev-build overlay and a target dir of its own.
#
#   scripts/qwen-engine.sh            the engine tests: tiny model against transformers,
#                                     `vadf plugins` and `vadf hvts plan` on it
#   scripts/qwen-engine.sh build --release --features qwen-local     the vadf binary
#
# Set-up, idempotent and cached: the virtualenv (scripts/env.sh), transformers
# and pillow for the fixture and the reference (scripts/requirements-qwen.txt),
# and the patched mistralrs-core under ~/.cache/vadf-rs/patched, re-made when
# vlm-providers/qwen-local/patches/mistralrs-core-0.8.1.patch changes.
# Cargo records a [patch] in Cargo.lock; the committed lock is put back after.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export CARGO_TARGET_DIR="${VADF_QWEN_TARGET_DIR:-$HOME/.cache/vadf-rs/qwen-target}"
source scripts/env.sh

bash scripts/pip-requirements.sh scripts/requirements-qwen.txt

crate=mistralrs-core-0.8.1
patch_file="$PWD/vlm-providers/qwen-local/patches/$crate.patch"
patched="$HOME/.cache/vadf-rs/patched/$crate"
want="$(sha256sum "$patch_file" | cut -d' ' -f1)"
if [ "$(cat "$patched/.vadf-patch" 2>/dev/null)" != "$want" ]; then
  registry="${CARGO_HOME:-$HOME/.cargo}/registry/cache"
  archive() { ls "$registry"/*/"$crate.crate" 2>/dev/null | head -1; }
  if [ -z "$(archive)" ]; then
    echo "qwen-engine: downloading $crate" >&2
    cargo fetch --target "$(rustc -vV | sed -n 's/^host: //p')" >&2
  fi
  [ -n "$(archive)" ] || { echo "qwen-engine: cargo fetch did not download $crate" >&2; exit 1; }
  echo "qwen-engine: patching $crate into $patched" >&2
  mkdir -p "$(dirname "$patched")"
  work="$(mktemp -d "$patched.XXXXXX")"
  tar -xzf "$(archive)" -C "$work"
  if command -v patch >/dev/null; then
    (cd "$work/$crate" && patch -p1 --quiet --forward < "$patch_file")
  else
    (cd "$work/$crate" && git apply -p1 "$patch_file")
  fi
  echo "$want" > "$work/$crate/.vadf-patch"
  rm -rf "$patched"
  mv "$work/$crate" "$patched"
  rmdir "$work"
fi

lock_backup="$(mktemp)"
cp Cargo.lock "$lock_backup"
trap 'cp "$lock_backup" Cargo.lock; rm -f "$lock_backup"' EXIT
export VADF_PYTHON="$VIRTUAL_ENV/bin/python"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
# The --config flags go after the subcommand: external ones (clippy) forward
# their arguments to cargo but not cargo's own options before them.
cargo_qwen() {
  local sub="$1"
  shift
  cargo "$sub" --config vlm-providers/qwen-local/fast-build.toml \
    --config "patch.crates-io.mistralrs-core.path=\"$patched\"" "$@"
}
if [ $# -eq 0 ]; then
  cargo_qwen test -p vadf-qwen-local --features engine --no-fail-fast
  cargo_qwen test -p vadf --features qwen-local --test qwen_local --no-fail-fast
else
  cargo_qwen "$@"
fi
