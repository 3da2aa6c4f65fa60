#!/usr/bin/env bash
# ffmpeg's libraries for the `video` feature (vadf-data: LeRobot datasets whose
# cameras are mp4 videos), from Debian's packages, and libclang for the
# bindings ffmpeg-sys-next generates. Idempotent: does nothing when present.
set -euo pipefail
pkgs="libavformat-dev libavcodec-dev libavutil-dev libswscale-dev pkg-config libclang-dev clang"
if pkg-config --exists libavformat libavcodec libavutil libswscale 2>/dev/null \
  && compgen -G "/usr/lib/llvm-*/lib/libclang.so*" >/dev/null; then
  exit 0
fi
if ! command -v apt-get >/dev/null; then
  echo "video-deps: no apt-get here: install ffmpeg's development libraries (libavformat, libavcodec, libavutil, libswscale, found by pkg-config) and libclang, then rerun" >&2
  exit 1
fi
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
echo "video-deps: installing Debian's $pkgs" >&2
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get install -y -q --no-install-recommends $pkgs >&2 \
  || { $sudo apt-get update -q >&2 && $sudo apt-get install -y -q --no-install-recommends $pkgs >&2; }
