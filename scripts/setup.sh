#!/usr/bin/env bash
# One-time set-up of everything castex and its test suite need on a Debian machine.
# Idempotent: fast when everything is already there. Sections are owned by the
# features that need them; keep each one guarded so a rerun does nothing.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
# Mitsuba 3's LLVM (CPU) variant, used only by the renderer's cross-check tests,
# needs LLVM 19; the default LLVM crashes at render time.
dpkg -s libllvm19 >/dev/null 2>&1 || need_apt+=(libllvm19)
if ((${#need_apt[@]})); then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

# Python package (pins torch==2.13.0; see README for CUDA installs).
python -m pip install -q -e ".[test]"
