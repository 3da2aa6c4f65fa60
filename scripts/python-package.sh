#!/usr/bin/env bash
# Builds the `vadf` Python package (python/: pyo3 + pyo3-tch, maturin) and
# installs it into the project virtualenv, so `import vadf` works there.
# Idempotent: cargo rebuilds only what changed, and the wheel is reinstalled
# only when it differs from the installed one. The extension links the venv's
# torch 2.13.0 (tch 0.26's libtorch, libtorch_python included); its crate is
# outside the root workspace so that the `vadf` binary does not link
# libtorch_python (python/Cargo.toml). `--release` builds the release profile.
# The wheel is not "repaired" (--auditwheel skip): the libraries it needs are
# torch's, loaded by the `import torch` that `import vadf` starts with.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh >/dev/null
profile=dev
[ "${1:-}" = "--release" ] && profile=release
bash scripts/pip-requirements.sh scripts/requirements-python.txt
wheels="$CARGO_TARGET_DIR/wheels-$profile"
rm -rf "$wheels"
echo "python-package: building the vadf wheel ($profile profile)" >&2
"$VIRTUAL_ENV/bin/maturin" build --quiet --manifest-path python/Cargo.toml --profile "$profile" \
  --interpreter "$VIRTUAL_ENV/bin/python" --auditwheel skip --out "$wheels" >&2
wheel="$(ls "$wheels"/vadf-*.whl)"
sum="$(sha256sum "$wheel" | cut -d' ' -f1)"
installed="$VIRTUAL_ENV/.vadf-python-wheel"
if [ "$(cat "$installed" 2>/dev/null)" != "$sum" ]; then
  "$VIRTUAL_ENV/bin/pip" install --quiet --no-deps --force-reinstall "$wheel" >&2
  echo "$sum" > "$installed"
fi
"$VIRTUAL_ENV/bin/python" -c 'import vadf; print(f"python-package: vadf {vadf.__version__} installed (torch {vadf.TORCH_VERSION})")' >&2
