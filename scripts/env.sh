# Source me: the environment tch and the tools need. Runs the set-up first
# (idempotent, cached), then exports:
#   VIRTUAL_ENV/PATH        the project-local virtualenv (python3 with torch, gym-pusht, zarr...)
#   LIBTORCH_USE_PYTORCH=1  tch links the libtorch inside that torch wheel
#   LD_LIBRARY_PATH         so binaries find libtorch at run time
#   CARGO_TARGET_DIR        a cache outside the clone (kept across fresh clones), unless already set
_vadf_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$_vadf_root/scripts/setup.sh" || return 1 2>/dev/null || exit 1
export VIRTUAL_ENV="${VADF_VENV:-$_vadf_root/.venv}"
export PATH="$VIRTUAL_ENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
_vadf_torch_lib="$(echo "$VIRTUAL_ENV"/lib/python3*/site-packages/torch/lib)"
export LD_LIBRARY_PATH="$_vadf_torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/vadf-rs/target}"
export VADF_ROOT="$_vadf_root"
unset _vadf_torch_lib
