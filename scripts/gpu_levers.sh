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
#   ROWS="bfloat16;|bfloat16;--xla_gpu_triton_gemm_any=true" PHASES=rollout,train SEEDS=5 bash scripts/gpu_levers.sh
#                                                               # explicit rows (dtype;XLA flags), the rollout too
#   ROWS="bfloat16;;--set pad_hidden_to=8" ...                  # a row's third field: more trainer flags
#   ROWS="bfloat16;;--set pad_hidden_to=64|bfloat16;;--set pad_hidden_to=64 --set gemm_reductions=true" SEEDS=5 \
#     bash scripts/gpu_levers.sh                                # the batch-axis gradient sums as GEMMs (GemmDense)
#   ROWS="bfloat16;;--set pad_hidden_to=64|bfloat16;;--set pad_hidden_to=64 --set fused_critics=true|bfloat16;;--set \
#     pad_hidden_to=64 --set fused_critics=true;GLOBEX_FUSED_BLOCK_ROWS=128 GLOBEX_FUSED_WARPS=16" SEEDS=5 \
#     bash scripts/gpu_levers.sh                                # the critics as fused Pallas kernels; a row's
#                                                               # fourth field: environment settings for its process
# PHASES (train) picks the phases timed; NO_FLOOR=1 skips the rollout's raw mjx.step floor; LIMIT (240) bounds a row.
set -u
OUT=${1:-${OUT:-runs/gpu}}; mkdir -p "$OUT"
source scripts/gpu_env.sh || exit 1
SEEDS=${SEEDS:-1,5}
floor=(); [ -n "${NO_FLOOR:-}" ] && floor=(--no-floor)
rows=()
if [ -n "${ROWS:-}" ]; then
  IFS='|' read -r -a rows <<< "$ROWS"
else
  IFS='|' read -r -a sets <<< "${XLA_SETS-}"; [ ${#sets[@]} -gt 0 ] || sets=("")
  for dt in ${DTYPES:-float32 bfloat16}; do for f in "${sets[@]}"; do rows+=("$dt;$f"); done; done
fi
for i in "${!rows[@]}"; do
  IFS=';' read -r dt flags more envs <<< "${rows[$i]}"
  echo "== row $i: compute_dtype=$dt, XLA_FLAGS='$flags', more: '$more', environment: '$envs'"
  s=$(date +%s)
  env $envs XLA_FLAGS="$flags" timeout "${LIMIT:-240}" python3 -m experiments.speed trainer --env cheetah-vel --seeds "$SEEDS" \
    --phases "${PHASES:-train}" --no-fused --repeats 2 --set matmul_precision=high --set compute_dtype="$dt" \
    $more "${floor[@]}" --out "$OUT/levers-row$i.md" 2>&1 | grep -v -i warn | tail -14
  echo "row $i: wall $(( $(date +%s) - s )) s"
done
