#!/usr/bin/env bash
# Speed levers on the GPU, one at a time against the same baseline in the same process family:
# the train phase of cheetah-vel (paper preset) at 1 and 5 seeds, `high`, float32 against bfloat16 compute.
# Usage (on the GPU machine, .whl carried): bash scripts/gpu_levers.sh [OUT_DIR]
set -u
OUT=${1:-${OUT:-runs/gpu}}; mkdir -p "$OUT"
source scripts/gpu_env.sh || exit 1
SEEDS=${SEEDS:-1,5}
for dt in ${DTYPES:-float32 bfloat16}; do
  timeout "${LIMIT:-240}" python3 -m experiments.speed trainer --env cheetah-vel --seeds "$SEEDS" --phases train \
    --no-fused --repeats 2 --set matmul_precision=high --set compute_dtype="$dt" --out "$OUT/train-$dt.md" \
    2>&1 | grep -v -i warn | tail -12
done
