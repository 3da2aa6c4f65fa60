#!/usr/bin/env bash
# The fuzz targets (fuzz/, cargo-fuzz over libFuzzer, nightly Rust).
#
#   scripts/fuzz.sh SECONDS [TARGET...]          a campaign: each target (default:
#       all) for SECONDS from its corpus and seeds, new inputs kept in the
#       working corpus (then `--minimize` to commit them)
#   scripts/fuzz.sh --smoke SECONDS [TARGET...]  the same, keeping nothing (what
#       scripts/test.sh runs)
#   scripts/fuzz.sh --minimize [TARGET...]       `cargo fuzz cmin` of the working
#       corpus, packed into fuzz/corpus/<target>.tar.xz (the committed corpus)
#
# The committed corpus is one small archive per target; the working corpus
# it is unpacked into lives outside the clone (~/.cache/vadf-rs/fuzz-corpus),
# unpacked again whenever the archive changes.
#
# A crash, timeout or out-of-memory stops that target and fails the run; the
# input is left under fuzz/artifacts/<target>/. Turn it into a regression
# test (fuzz/README.md). The nightly build lives in its own cached target dir.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
export CARGO_TARGET_DIR="$HOME/.cache/vadf-rs/fuzz-target"
mode=campaign
case "${1:-}" in
  --smoke) mode=smoke; shift ;;
  --minimize) mode=minimize; shift ;;
esac
seconds=0
if [ "$mode" != minimize ]; then
  seconds="${1:?usage: scripts/fuzz.sh [--smoke] SECONDS [TARGET...]}"
  shift
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "fuzz: installing cargo-fuzz (once)" >&2
  cargo install cargo-fuzz --locked --version 0.13.2 >&2
fi
cd fuzz
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  mapfile -t targets < <(cargo +nightly fuzz list)
fi
# No sanitizer: the parsers are safe Rust; what is looked for is panics,
# aborts, hangs and memory past the limit (libFuzzer's own checks).
cargo +nightly fuzz build -s none >&2
# The working corpus of target $1, unpacked from its archive when that changed.
working_corpus() {
  local work="$HOME/.cache/vadf-rs/fuzz-corpus/$1" archive="corpus/$1.tar.xz" sha=none
  [ -f "$archive" ] && sha="$(sha256sum "$archive" | cut -d' ' -f1)"
  if [ "$(cat "$work.sha" 2>/dev/null)" != "$sha" ]; then
    rm -rf "$work" && mkdir -p "$work"
    [ -f "$archive" ] && tar -C "$work" -xJf "$archive"
    echo "$sha" > "$work.sha"
  fi
  echo "$work"
}
status=0
for t in "${targets[@]}"; do
  work="$(working_corpus "$t")"
  if [ "$mode" = minimize ]; then
    cargo +nightly fuzz cmin -s none "$t" "$work" -- -max_len=65536 >&2
    tar -C "$work" -cf - . | xz -9 > "corpus/$t.tar.xz"
    sha256sum "corpus/$t.tar.xz" | cut -d' ' -f1 > "$work.sha"
    echo "fuzz: corpus/$t.tar.xz: $(ls "$work" | wc -l) inputs, $(du -h "corpus/$t.tar.xz" | cut -f1)" >&2
    continue
  fi
  dirs=("$work" "seeds/$t")
  if [ "$mode" = smoke ]; then
    dirs=("$(mktemp -d)" "${dirs[@]}")
  fi
  echo "fuzz: $t for ${seconds}s" >&2
  log="$(mktemp)"
  if ! cargo +nightly fuzz run -s none "$t" "${dirs[@]}" -- \
    -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10 -max_len=65536 \
    -print_final_stats=1 >"$log" 2>&1; then
    status=1
    echo "fuzz: $t FAILED; its output ends with:" >&2
    tail -40 "$log" >&2
  fi
  grep -E '^stat::(number_of_executed_units|new_units_added|peak_rss_mb)' "$log" >&2 || true
  rm -f "$log"
  if [ "$mode" = smoke ]; then rm -rf "${dirs[0]}"; fi
done
exit "$status"
