#!/usr/bin/env bash
# Idempotent, cached set-up: a project-local virtualenv with libtorch (torch from
# PyPI) and what the binary's Python sides need (requirements.txt), pinned; the
# test packages come on top in scripts/test.sh (requirements-test.txt). Prints the
# environment to source on stdout when called as `scripts/setup.sh --print-env`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${VADF_VENV:-$root/.venv}"
reqs="$root/scripts/requirements.txt"
stamp="$venv/.vadf-requirements.sha"
want="$(sha256sum "$reqs" | cut -d' ' -f1)"

if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating virtualenv $venv" >&2
  python3 -m venv "$venv"
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing pinned Python packages (torch for libtorch; first time ~1-2 min, cached by pip afterwards)" >&2
  "$venv/bin/python" -m pip install -q --upgrade pip >&2
  "$venv/bin/python" -m pip install -q -r "$reqs" >&2
  echo "$want" > "$stamp"
fi
