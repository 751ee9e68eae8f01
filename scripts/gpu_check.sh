#!/usr/bin/env bash
# The prepared GPU check of issue 12 (item 6), one command on a machine with CUDA:
#
#   bash scripts/gpu_check.sh [OUTDIR]
#
# It uses the python3 on PATH (a torch with CUDA; nothing is installed) and the package from
# src/, and writes one log per step to OUTDIR (default: $OUT, else ./gpu_check_out):
#   env      the GPU and torch
#   tests    tests/test_gpu.py: CUDA-graph inference, a GPU training step, the guard on the GPU, the simulator on the GPU
#   latency  po4ao bench latency --device cuda: the paper's Table 3-4 rows (control step p50/p99
#            per history length, training seconds per episode; goals: p50 <= 100 us at k = 32)
#   train    po4ao bench train --device cuda: paper and cpu presets, grouped ensemble vs a loop
#            (goal: the paper preset's round <= 0.3 s per episode)
#   sim      po4ao bench sim --device cuda, batched totals (goal >= 100 000 frames/s), extruded
#            and periodic screens
# Each step has its own timeout (the whole fits in ~7 minutes) and a failed step does not stop
# the others; the last line of each log is its exit status.  GPU_CHECK_DEVICE=cpu and
# GPU_CHECK_QUICK=1 run the same steps on the CPU, smaller: a check of this script itself.
set -uo pipefail
cd "$(dirname "$0")/.."
OUTDIR=${1:-${OUT:-gpu_check_out}}
DEV=${GPU_CHECK_DEVICE:-cuda}
PY=${PYTHON:-python3}
mkdir -p "$OUTDIR"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 PO4AO_GPU_TEST_DEVICE="$DEV"
if [ "${GPU_CHECK_QUICK:-0}" = 1 ]; then
  LAT=(--frames 300 --history 4 --history 16) TRAIN=(--preset quick --steps 2) SIM=(--frames 300) BATCH=4 BIG=16
else
  LAT=(--frames 3000) TRAIN=(--steps 5) SIM=(--frames 2000) BATCH=64 BIG=1024
fi

step() {  # step NAME TIMEOUT_S CMD...: run, log to OUTDIR/NAME.log, show its tail
  local name=$1 t=$2
  shift 2
  echo "== $name: $*"
  timeout "$t" "$@" > "$OUTDIR/$name.log" 2>&1
  echo "rc=$?" >> "$OUTDIR/$name.log"
  tail -n 30 "$OUTDIR/$name.log"
}

step env 30 bash -c "(nvidia-smi -L || true); $PY -c 'import torch; print(\"torch\", torch.__version__, \"cuda\", torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else \"-\")'"
step tests 120 "$PY" -m pytest -q -p no:cacheprovider tests/test_gpu.py
step latency 150 "$PY" -m po4ao.cli bench latency --device "$DEV" "${LAT[@]}" --json
step train 90 "$PY" -m po4ao.cli bench train --device "$DEV" "${TRAIN[@]}" --json
step sim 90 bash -c "$PY -m po4ao.cli bench sim --device $DEV --batch $BATCH ${SIM[*]} --json && \
  $PY -m po4ao.cli bench sim --device $DEV --batch $BIG --set atmosphere.screens=periodic ${SIM[*]} --json"
echo "logs in $OUTDIR"
