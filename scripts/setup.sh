#!/usr/bin/env bash
# One-time set-up of everything castex and its test suite need on a Debian machine.
# Idempotent: fast when everything is already there. Sections are owned by the
# features that need them; keep each one guarded so a rerun does nothing.
# --dry-run prints each install command (prefixed "+ ") instead of running it: what a user would get.
set -euo pipefail
cd "$(dirname "$0")/.."
dry_run=0
[ "${1:-}" = "--dry-run" ] && dry_run=1
run() { if ((dry_run)); then echo "+ $*"; else "$@"; fi; }

# The Python to install into: $PYTHON (the Makefile passes the active venv's), else python, else python3.
PYTHON="${PYTHON:-$(command -v python || command -v python3)}"

# --- System packages: the only step that needs root. -----------------------------------------------
need_apt=()
# Mitsuba 3's LLVM (CPU) variant, used only by the renderer's cross-check tests,
# needs LLVM 19; the default LLVM crashes at render time.
dpkg -s libllvm19 >/dev/null 2>&1 || need_apt+=(libllvm19)
# Export tests (docs/export.md): Node runs the Khronos glTF validator and drives
# Debian's Chromium (playwright-core, no browser download) to open report.html.
command -v node >/dev/null 2>&1 || need_apt+=(nodejs)
command -v npm >/dev/null 2>&1 || need_apt+=(npm)
[ -x /usr/bin/chromium ] || need_apt+=(chromium)
if ((${#need_apt[@]})); then
  if [ "$(id -u)" -eq 0 ]; then as_root=()
  elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then as_root=(sudo -n)
  else as_root=(none)
  fi
  if [ "${as_root[0]:-}" = none ]; then
    # Not root and no password-less sudo: say what to run as root, then go on with what a user can install.
    # The tests that need these tools then fail under --require-tools with the tool's name.
    echo "setup.sh: skipping the system packages (needs root): as root run" >&2
    echo "  apt-get update && apt-get install -y --no-install-recommends ${need_apt[*]}" >&2
  else
    export DEBIAN_FRONTEND=noninteractive
    run "${as_root[@]}" apt-get update -qq
    run "${as_root[@]}" apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
  fi
fi

# --- Everything below runs as the current user (no root). ------------------------------------------
# Python package (pins torch==2.13.0; see README for CUDA installs). Skipped when nothing changed: pip's resolver
# costs ≈ 28 CPU-s on every `make test` even when all is installed. "Nothing changed": a stamp beside the install
# (in $PYTHON's prefix, one per checkout) holds the sha256 of the pyproject.toml last installed from here, and an
# isolated $PYTHON (-I: no cwd, no PYTHONPATH) imports castex from this checkout and finds every distribution
# its metadata requires, the [test] extra's included, at a version the requirement admits. Else pip runs.
# (CASTEX_SETUP_STAMP names another stamp file: tests/test_make.py)
pyproject_sha=$(sha256sum pyproject.toml | cut -d' ' -f1)
pip_stamp="${CASTEX_SETUP_STAMP:-$("$PYTHON" -c 'import sys; print(sys.prefix)' 2>/dev/null)/.castex-setup-$(printf %s "$PWD" | sha256sum | cut -c1-16)}"
installed_here() {
  [ "$(cat "$pip_stamp" 2>/dev/null)" = "$pyproject_sha" ] || return 1
  "$PYTHON" -I - "$PWD" <<'PY' 2>/dev/null
import importlib.metadata as md, importlib.util, pathlib, sys
from packaging.requirements import Requirement
spec = importlib.util.find_spec("castex")
if spec is None or pathlib.Path(spec.origin).resolve() != pathlib.Path(sys.argv[1], "castex", "__init__.py").resolve():
    sys.exit(1)
for line in md.requires("castex") or []:
    req = Requirement(line)
    if req.marker is None or req.marker.evaluate({"extra": "test"}):
        if not req.specifier.contains(md.version(req.name), prereleases=True):  # md.version raises if absent
            sys.exit(1)
PY
}
if ! installed_here; then
  run "$PYTHON" -m pip install -q -e ".[test]"
  ((dry_run)) || { echo "$pyproject_sha" > "$pip_stamp"; } 2>/dev/null || true  # unwritable prefix: pip runs next time
fi

# Evaluation (castex/eval, docs/evaluation.md).
# 1. torch-fidelity supplies InceptionV3 for FID/KID; --no-deps because its torchvision
#    requirement is only for datasets/other extractors, and PyPI's torchvision is a CUDA
#    build that cannot load against a CPU-only torch (castex imports just the Inception part).
"$PYTHON" -c "import importlib.util as u, sys; sys.exit(u.find_spec('torch_fidelity') is None)" 2>/dev/null \
  || run "$PYTHON" -m pip install -q --no-deps "torch-fidelity==0.4.0"
# 2. Blender as a Python module (bpy, Cycles) for the protocol renders, in its own venv:
#    bpy 5.0.1 needs Python 3.11 and pins numpy<2, which must not touch this environment.
blender_venv="${CASTEX_BLENDER_VENV:-$HOME/.cache/castex/blender-venv}"
if ! "$blender_venv/bin/python" -c "import bpy" >/dev/null 2>&1; then
  if "$PYTHON" -c "import sys; sys.exit(sys.version_info[:2] != (3, 11))"; then
    run "$PYTHON" -m venv "$blender_venv"
    run "$blender_venv/bin/python" -m pip install -q "bpy==5.0.1"
  else
    echo "setup.sh: bpy 5.0.1 needs Python 3.11; set CASTEX_BLENDER_PYTHON to a Python with bpy for castex eval" >&2
  fi
fi

# Export tests: gltf-validator + playwright-core (+ @google/model-viewer, the source of the
# vendored viewer) into tests/js/node_modules, pinned by tests/js/package-lock.json.
# Project-local, never global; skipped when the lock file has not changed since the last install.
js_stamp=tests/js/node_modules/.castex-lock-sha256
js_lock_sha=$(sha256sum tests/js/package-lock.json | cut -d' ' -f1)
if [ "$(cat "$js_stamp" 2>/dev/null)" != "$js_lock_sha" ]; then
  if ! command -v npm >/dev/null 2>&1; then
    echo "setup.sh: skipping the npm tools (tests/js): npm is not installed (see the system packages above)" >&2
  elif ((dry_run)); then
    echo "+ (cd tests/js && npm ci --no-audit --no-fund --no-update-notifier --loglevel=error)"
  else
    (cd tests/js && npm ci --no-audit --no-fund --no-update-notifier --loglevel=error)
    echo "$js_lock_sha" > "$js_stamp"
  fi
fi
