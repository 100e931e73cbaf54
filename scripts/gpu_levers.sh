#!/usr/bin/env bash
# Speed levers on the GPU, one at a time against the same baseline in the same process family: the train phase
# of cheetah-vel (paper preset) at SEEDS (1 and 5), `high`, for each compute dtype (DTYPES: float32 bfloat16) and
# each set of XLA flags (XLA_SETS, sets separated by '|'; an empty set is the baseline). Each row is its own
# process, so a flag set reaches the whole compile; speed's table names the XLA_FLAGS it ran with.
#
#   bash scripts/gpu_levers.sh [OUT_DIR]                        # on the GPU machine, .whl carried
#   DTYPES=float32 XLA_SETS="|--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL|--xla_gpu_graph_min_graph_size=1" \
#     bash scripts/gpu_levers.sh                                # command buffers (CUDA graphs) for the step loop:
#                                                               # the step is about 315 kernels, launch-bound at 1 seed
set -u
OUT=${1:-${OUT:-runs/gpu}}; mkdir -p "$OUT"
source scripts/gpu_env.sh || exit 1
SEEDS=${SEEDS:-1,5}
IFS='|' read -r -a sets <<< "${XLA_SETS-}"; [ ${#sets[@]} -gt 0 ] || sets=("")
for dt in ${DTYPES:-float32 bfloat16}; do
  for i in "${!sets[@]}"; do
    flags=${sets[$i]}
    echo "== compute_dtype=$dt, XLA_FLAGS='$flags'"
    XLA_FLAGS="$flags" timeout "${LIMIT:-240}" python3 -m experiments.speed trainer --env cheetah-vel --seeds "$SEEDS" \
      --phases train --no-fused --repeats 2 --set matmul_precision=high --set compute_dtype="$dt" \
      --out "$OUT/train-$dt-flags$i.md" 2>&1 | grep -v -i warn | tail -12
  done
done
