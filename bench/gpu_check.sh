#!/usr/bin/env bash
# The one prepared device check (issue #15, DESIGN §7): ≤ 8 min on one H100/A100, no weights.
#
#   bash bench/gpu_check.sh                 # on a CUDA machine: writes bench/RESULTS-gpu.md
#   bash bench/gpu_check.sh --cpu-dry-run   # tiny shapes on CPU (< 2 min, CI): writes a temp file
#   bash bench/gpu_check.sh --out FILE      # write the results somewhere else
#
# It runs every section script bench/gpu_check_<name>.py in a fixed order: the known
# ones first (env raster step memory e2e oom), then any other gpu_check_*.py in
# name order (C locale), so a new section needs no edit here. Each section prints one
# markdown section to stdout and gets the flag --cpu-dry-run in a dry run. Every
# section runs under its own time limit (and all of them under a total budget); a
# section that fails or times out is reported in the file with the tail of its
# stderr, and the others still run. Exit status: 0 when every section passed, 1 otherwise.
#
# Environment: GPU_CHECK_DIR (where the section scripts are; default: this folder),
# GPU_CHECK_BUDGET_S (total, default 470 on CUDA, 170 dry run), GPU_CHECK_TIMEOUT_S
# (cap per section), PYTHON (default: python), GPU_CHECK_FORK_SERVER=0 (dry run: a fresh
# interpreter per section, as on a GPU; default: one fork server, bench/gpucheck_forkserver.py).
# Sections share a scratch folder, GPU_CHECK_WORK (the raster section, run first, records there
# whether nvdiffrast built; the others then rasterize with nvdiffrast, or with Embree when it did not).
set -u

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/.." && pwd)"
SECTIONS_DIR="${GPU_CHECK_DIR:-$HERE}"
PY="${PYTHON:-python}"
DRY=0
OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu-dry-run) DRY=1 ;;
    --out) shift; OUT="${1:?--out needs a file}" ;;
    -h|--help) sed -n '2,20p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "error: $1: unknown argument; use --cpu-dry-run and/or --out FILE" >&2; exit 2 ;;
  esac
  shift
done

if [ "$DRY" = 1 ]; then
  FLAG=(--cpu-dry-run)
  OUT="${OUT:-${TMPDIR:-/tmp}/castex-gpu-check-dry-run/RESULTS-gpu.md}"
  BUDGET="${GPU_CHECK_BUDGET_S:-170}"
  export CUDA_VISIBLE_DEVICES=""   # a dry run never touches a GPU, even where there is one
else
  FLAG=()
  OUT="${OUT:-$REPO/bench/RESULTS-gpu.md}"
  BUDGET="${GPU_CHECK_BUDGET_S:-470}"
  # nvdiffrast's JIT build (raster section) is cached and reused by the later sections only if
  # every process compiles for the same architectures: this GPU's, which is also the fastest build
  if [ -z "${TORCH_CUDA_ARCH_LIST:-}" ] && command -v nvidia-smi > /dev/null 2>&1; then
    cap="$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | head -n 1 | tr -d ' ')"
    [ -n "$cap" ] && export TORCH_CUDA_ARCH_LIST="$cap"
  fi
fi
mkdir -p "$(dirname "$OUT")"

# seconds each known section may take on a GPU (dry run: all capped by the budget)
declare -A LIMIT=([env]=60 [step]=150 [memory]=120 [raster]=180 [e2e]=180 [oom]=90)
DEFAULT_LIMIT=120
ORDER=(env raster step memory e2e oom)

sections=()
for name in "${ORDER[@]}"; do
  [ -f "$SECTIONS_DIR/gpu_check_$name.py" ] && sections+=("$name")
done
while IFS= read -r f; do
  name="$(basename "$f" .py)"; name="${name#gpu_check_}"
  case " ${ORDER[*]} " in *" $name "*) continue ;; esac
  sections+=("$name")
done < <(LC_ALL=C ls -1 "$SECTIONS_DIR"/gpu_check_*.py 2>/dev/null | LC_ALL=C sort)

WORK="$(mktemp -d "${TMPDIR:-/tmp}/castex-gpu-check.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
export GPU_CHECK_WORK="$WORK/shared"
mkdir -p "$GPU_CHECK_WORK"
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1

# Dry run only: the sections run as children of one interpreter that imported torch, diffusers and castex
# once (bench/gpucheck_forkserver.py); where it does not come up, each runs in a fresh interpreter, as on a GPU.
RUN=("$PY")
server=""
if [ "$DRY" = 1 ] && [ "$SECTIONS_DIR" = "$HERE" ] && [ "${GPU_CHECK_FORK_SERVER:-1}" != 0 ]; then
  sock="$WORK/forkserver.sock"
  "$PY" "$HERE/gpucheck_forkserver.py" serve "$sock" > "$WORK/forkserver.log" 2>&1 &
  server=$!
  for _ in $(seq 1 1800); do
    { [ -S "$sock" ] || ! kill -0 "$server" 2>/dev/null; } && break
    sleep 0.1
  done
  if [ -S "$sock" ]; then RUN=("$PY" "$HERE/gpucheck_forkserver.py" run "$sock")
  else echo "[gpu_check] fork server did not start: fresh interpreters ($(tail -n 1 "$WORK/forkserver.log"))" >&2; fi
fi
trap '[ -n "$server" ] && kill "$server" 2>/dev/null; rm -rf "$WORK"' EXIT

start=$(date +%s)
failed=0
summary=()
body="$WORK/body.md"
: > "$body"
for name in "${sections[@]}"; do
  elapsed=$(( $(date +%s) - start ))
  left=$(( BUDGET - elapsed ))
  limit="${LIMIT[$name]:-$DEFAULT_LIMIT}"
  [ "$DRY" = 1 ] && limit="$BUDGET"  # the GPU limits do not fit a shared CPU: a dry run is capped by its budget
  [ -n "${GPU_CHECK_TIMEOUT_S:-}" ] && [ "$GPU_CHECK_TIMEOUT_S" -lt "$limit" ] && limit="$GPU_CHECK_TIMEOUT_S"
  [ "$left" -lt "$limit" ] && limit="$left"
  if [ "$limit" -lt 5 ]; then
    printf '\n## %s\n\n- SKIPPED: the total budget of %s s was spent before this section\n' "$name" "$BUDGET" >> "$body"
    summary+=("| $name | skipped | 0 |"); failed=1; continue
  fi
  t0=$(date +%s)
  echo "[gpu_check] $name (limit ${limit}s)" >&2
  timeout --kill-after=10 "$limit" "${RUN[@]}" "$SECTIONS_DIR/gpu_check_$name.py" "${FLAG[@]}" \
    > "$WORK/$name.out" 2> "$WORK/$name.err"
  rc=$?
  dt=$(( $(date +%s) - t0 ))
  if [ "$rc" = 0 ]; then
    cat "$WORK/$name.out" >> "$body"
    summary+=("| $name | ok | $dt |")
  else
    failed=1
    if [ "$rc" = 124 ] || [ "$rc" = 137 ]; then status=TIMEOUT; why="TIMEOUT after ${limit} s"
    else status=FAILED; why="FAILED (exit $rc)"; fi
    summary+=("| $name | $status | $dt |")
    {
      printf '\n## %s\n\n- %s: output so far and the last lines of stderr follow\n' "$name" "$why"
      [ -s "$WORK/$name.out" ] && { printf '\n'; cat "$WORK/$name.out"; }
      printf '\n```\n'; tail -n 25 "$WORK/$name.err"; printf '```\n'
    } >> "$body"
  fi
  echo "[gpu_check] $name: rc=$rc in ${dt}s" >&2
done
total=$(( $(date +%s) - start ))
if [ -n "$server" ]; then  # waited for: its sections' CPU time counts in ours
  kill "$server" 2>/dev/null; wait "$server" 2>/dev/null; server=""
fi

tmp="$OUT.tmp.$$"
{
  if [ "$DRY" = 1 ]; then
    echo "# GPU check (CPU dry run: tiny shapes, numbers are not GPU results)"
  else
    echo "# GPU check"
  fi
  echo
  echo "- command: \`bash bench/gpu_check.sh${FLAG[*]:+ ${FLAG[*]}}\`; total wall time ${total} s (budget ${BUDGET} s)"
  echo "- written: $(date -u '+%Y-%m-%d %H:%M UTC')"
  [ "${#RUN[@]}" -gt 1 ] && echo "- dry run: each section a child of one interpreter that imported torch, diffusers and castex once (bench/gpucheck_forkserver.py)"
  echo
  echo "| section | status | seconds |"
  echo "|---|---|---|"
  printf '%s\n' "${summary[@]}"
  cat "$body"
} > "$tmp" && mv -f "$tmp" "$OUT"
echo "[gpu_check] wrote $OUT (${total}s)" >&2
exit "$failed"
