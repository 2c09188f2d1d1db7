#!/usr/bin/env bash
# The prepared accelerator run: paper-size numbers in <= 9 minutes of one GPU.
#
#   benchmarks/device/run.sh OUT_DIR               # on the accelerator machine
#   benchmarks/device/run.sh --cpu-smoke OUT_DIR   # every part at toy sizes, ~2 min 15 s on a 2-core CPU
#
# Parts, in order, each under its own time limit (a slow part cannot eat the rest):
#   1 env      jax, devices, measured bf16 / fp32 matmul peak (the reference of every fraction)
#   2 stage1   `paper` hourglass forward and train-step patches/s at batch 64/256/1024,
#              float32 and bfloat16, fraction of peak; one window (64 patches + merge) vs
#              the paper's 80 / 20 ms
#   3 backend  PG-2-2048+D (grid 32) + CorrNet 12x128 + weighted DLT + LM over 1024 windows,
#              vmapped vs a Python loop, per window vs the paper's 3 + 20 ms
#   4 sweep    K = 8 PG members in one vmapped program vs one after another
#   5 train    `lm` preset, objects 1-3, synthesised there, the `paper` stage 1 with the best
#              CPU recipe for the remaining minutes, val peak error and 2-D 5 px
# Each part writes OUT_DIR/NN_part.json (as soon as a number exists) and one line of
# OUT_DIR/summary.txt; its log goes to OUT_DIR/NN_part.log. At most 8 files come back
# from the device tool: 5 JSON + summary + all.log.
#
# The machine has no internet and no project .venv: its Python has jax (CUDA), flax, optax,
# orbax, numpy, OpenCV, matplotlib, tqdm; the wheels `make device-wheels` puts in
# .device-wheels/ (trimesh, ml_collections; carry that folder) are installed with
# pip --no-index --no-deps into a temporary folder, which goes on PYTHONPATH with src/.
# PYTHON picks the interpreter (default python3; the CPU smoke test passes the venv's).
set -uo pipefail

SMOKE=""
if [[ "${1:-}" == "--cpu-smoke" ]]; then SMOKE="--smoke"; shift; fi
OUT="${1:-${OUT:-}}"
if [[ -z "$OUT" ]]; then echo "usage: $0 [--cpu-smoke] OUT_DIR" >&2; exit 2; fi
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
PY="${PYTHON:-python3}"
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
export PYTHONUNBUFFERED=1
START=$(date +%s)

SITE="$(mktemp -d -t hmapjax-site-XXXXXX)"
trap 'rm -rf "$SITE"' EXIT
if compgen -G "$REPO/.device-wheels/*.whl" > /dev/null; then
  echo "installing $(ls "$REPO"/.device-wheels/*.whl | wc -l) carried wheels into $SITE"
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$SITE" \
    "$REPO"/.device-wheels/*.whl || { echo "wheel install failed" >&2; exit 3; }
else
  echo "no .device-wheels/ (make device-wheels): using the interpreter's own packages"
fi
export PYTHONPATH="$SITE:$REPO/src${PYTHONPATH:+:$PYTHONPATH}"
"$PY" -c "import hmapjax, trimesh, ml_collections" \
  || { echo "hmapjax does not import with $PY (missing wheels? make device-wheels)" >&2; exit 3; }

if [[ -n "$SMOKE" ]]; then
  BUDGETS=(env:30 stage1:60 backend:60 sweep:45 train:120)
else
  BUDGETS=(env:40 stage1:120 backend:90 sweep:70 train:200)
fi
TOTAL_LIMIT=$([[ -n "$SMOKE" ]] && echo 330 || echo 540)
i=0
for spec in "${BUDGETS[@]}"; do
  part="${spec%%:*}"; budget="${spec##*:}"; i=$(( i + 1 ))
  used=$(( $(date +%s) - START ))
  if (( used + budget > TOTAL_LIMIT )); then
    budget=$(( TOTAL_LIMIT - used ))
    if (( budget < 10 )); then
      echo "$part: skipped (no time left)" | tee -a "$OUT/summary.txt"; continue
    fi
  fi
  echo "=== part $part (budget ${budget} s, ${used} s used)"
  # the part stops itself inside its budget; timeout is the backstop (+15 s grace)
  timeout --signal=TERM --kill-after=5 $(( budget + 15 )) \
    "$PY" -u "$HERE/parts.py" "$part" --out "$OUT" --budget "$budget" $SMOKE \
    2>&1 | tee "$OUT/$(printf '%02d' "$i")_$part.log"
  rc=${PIPESTATUS[0]}
  if (( rc != 0 )); then
    echo "$part: FAILED or stopped (exit $rc); its JSON keeps what it measured" \
      | tee -a "$OUT/summary.txt"
  fi
done
cat "$OUT"/0*_*.log > "$OUT/all.log" 2>/dev/null && rm -f "$OUT"/0*_*.log
echo "=== summary ($(( $(date +%s) - START )) s in all)"
cat "$OUT/summary.txt"
