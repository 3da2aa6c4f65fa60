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
# Cargo reuses this workspace's artifacts when the checkout moves (CI clones
# into a fresh folder; the target dir is shared), but they embed the old path
# (env!("CARGO_MANIFEST_DIR"): fixtures, the ARX5 sidecar, tools/). When the
# target dir was last used by another checkout (or nobody knows which), rebuild
# the workspace's own crates; the dependencies (tch, torch-sys...) stay cached.
_vadf_stamp="$CARGO_TARGET_DIR/vadf-checkout"
if [ "$(cat "$_vadf_stamp" 2>/dev/null)" != "$_vadf_root" ]; then
  if [ -d "$CARGO_TARGET_DIR" ]; then
    _vadf_pkgs="$(cd "$_vadf_root" && cargo metadata --no-deps --format-version 1 --offline 2>/dev/null \
      | python3 -c 'import json,sys; print(" ".join("-p " + p["name"] for p in json.load(sys.stdin)["packages"]))')"
    echo "env: $CARGO_TARGET_DIR was last used by $(cat "$_vadf_stamp" 2>/dev/null || echo "an unknown checkout"); cleaning this workspace's crates" >&2
    # shellcheck disable=SC2086
    [ -n "$_vadf_pkgs" ] && { (cd "$_vadf_root" && cargo clean --offline $_vadf_pkgs -q) || true; }
  fi
  mkdir -p "$CARGO_TARGET_DIR" && echo "$_vadf_root" > "$_vadf_stamp"
fi
unset _vadf_stamp _vadf_pkgs
unset _vadf_torch_lib
