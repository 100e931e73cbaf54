#!/usr/bin/env bash
# The speed issue's learning check on one GPU: the first EPOCHS (50) epochs of cheetah-vel, GLOBEX, paper preset,
# 5 seeds, at the reference setting (matmul_precision=highest, float32) and at each faster setting of SETTINGS, one
# training process per setting side by side (each with a share of the GPU's memory and of the CPU cores). Call it
# again on the same warm machine to resume them (their run directories and the compilation cache stay under
# runs/); each call stops them by SIGTERM after LIMIT seconds, which checkpoints. When every run has reached EPOCHS,
# `experiments.parity` compares each setting with the reference. Logs, metrics and parity tables go to $OUT.
#
#   bash scripts/gpu_parity.sh                   # on the GPU machine, .whl carried
#   ENV=point-robot EPOCHS=30 bash scripts/gpu_parity.sh
#   source scripts/gpu_env.sh && SETTINGS="highest=--set matmul_precision=highest;checked=$GPU_CHECKED_SET" \
#     bash scripts/gpu_parity.sh
#   source scripts/gpu_env.sh && REF=results/parity/cheetah-vel-highest50 \
#     SETTINGS="crit=$GPU_FAST_SET --set compute_dtype_scope=critics" bash scripts/gpu_parity.sh
#     # against a recorded reference run: every setting is a new one
# FIELDS: the config fields the settings may differ in (default: the speed options).
# REF: a reference run directory already made (in the checkout, e.g. results/parity/...): it is not rerun, and the
# comparisons pass --allow-commit-mismatch (say in the results which commits the two sides ran).
set -u
OUT=${OUT:-runs/gpu}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
source scripts/gpu_env.sh || exit 1
source scripts/gpu_lib.sh
ENV=${ENV:-cheetah-vel}; PRESET=${PRESET:-paper}; EPOCHS=${EPOCHS:-50}; SEEDS=${SEEDS:-0,1,2,3,4}; LIMIT=${LIMIT:-520}
RUNS=runs/parity; CACHE=runs/xla-cache; mkdir -p "$RUNS"
# NAME=FLAGS items separated by ';'; the first is the reference, unless REF names one.
REF=${REF:-}
SETTINGS=${SETTINGS:-"highest=--set matmul_precision=highest;fast=$GPU_FAST_SET"}
IFS=';' read -r -a items <<< "$SETTINGS"
names=(); for item in "${items[@]}"; do names+=("${item%%=*}"); done
if [ -n "$REF" ]; then
  [ -f "$REF/metrics.jsonl" ] || { echo "REF: no run directory at $REF" >&2; exit 2; }
  ref_dir=$REF; new_names=("${names[@]}"); mismatch=(--allow-commit-mismatch)
else
  ref_dir=$RUNS/$ENV-${names[0]}; new_names=("${names[@]:1}"); mismatch=()
fi
N=${#names[@]}; t0=$(date +%s)
for item in "${items[@]}"; do
  name=${item%%=*}; flags=${item#*=}
  dir=$RUNS/$ENV-$name
  if [ -d "$dir/checkpoints" ]; then
    args=(--resume "$dir")
  else
    # shellcheck disable=SC2206
    args=(--env "$ENV" --algo globex --preset "$PRESET" --seeds "$SEEDS" --out "$dir" --epochs "$EPOCHS"
          --set eval_every=1 $flags --overwrite)
  fi
  echo "$name: python -m experiments.train ${args[*]}" | tee -a "$OUT/parity.log"
  start_run "$name" "$OUT/parity-$name.log" -m experiments.train "${args[@]}"
done
wait_runs
echo "all stopped at $(( $(date +%s) - t0 )) s" | tee -a "$OUT/parity.log"
for name in "${names[@]}"; do last_epoch "$name" "$OUT/parity-$name.log" "$RUNS/$ENV-$name"; done
for name in "${new_names[@]}"; do
  python3 -m experiments.parity "$ref_dir" "$RUNS/$ENV-$name" "${mismatch[@]}" --field "${FIELDS:-matmul_precision,compute_dtype,compute_dtype_scope,pad_hidden_to,gemm_reductions,fused_critics,paired_critics,paired_encoders}" \
    --epochs "$EPOCHS" --out "$OUT/parity-$ENV-$name" 2>&1 | tail -14
done
dirs=(); for name in "${names[@]}"; do dirs+=("$RUNS/$ENV-$name"); done
pack_runs "$OUT/parity-runs.tgz" "${dirs[@]}"
