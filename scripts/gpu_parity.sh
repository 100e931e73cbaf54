#!/usr/bin/env bash
# The speed issue's learning check on one GPU: the first EPOCHS (50) epochs of cheetah-vel, GLOBEX, paper preset,
# 5 seeds, at the reference setting (matmul_precision=highest, float32) and at each faster setting of SETTINGS, one
# training process per setting side by side (each with a share of the GPU's memory and of the CPU cores). Call it
# again on the same warm machine to resume them (their run directories and the compilation cache stay under
# runs/); each call stops them by SIGTERM after LIMIT seconds, which checkpoints. When every run has reached EPOCHS,
# `experiments.parity` compares each setting with the reference. Logs, metrics and parity tables go to $OUT.
#
#   bash scripts/gpu_parity.sh                   # on the GPU machine, .whl carried
#   ENV=point-robot EPOCHS=100 bash scripts/gpu_parity.sh
set -u
OUT=${OUT:-runs/gpu}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
source scripts/gpu_env.sh || exit 1
ENV=${ENV:-cheetah-vel}; PRESET=${PRESET:-paper}; EPOCHS=${EPOCHS:-50}; SEEDS=${SEEDS:-0,1,2,3,4}; LIMIT=${LIMIT:-520}
RUNS=runs/parity; CACHE=runs/xla-cache; mkdir -p "$RUNS"
# NAME=FLAGS items separated by ';'; the first is the reference.
SETTINGS=${SETTINGS:-"highest=--set matmul_precision=highest;bf16=--set matmul_precision=high --set compute_dtype=bfloat16"}
IFS=';' read -r -a items <<< "$SETTINGS"
names=(); for item in "${items[@]}"; do names+=("${item%%=*}"); done
n=${#names[@]}; share=$(python3 -c "print(round(0.9 / $n, 2))"); cores=$(( $(nproc) / n ))
t0=$(date +%s); pids=(); core=0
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
  ( s=$(date +%s)
    XLA_PYTHON_CLIENT_MEM_FRACTION=$share taskset -c "$core-$(( core + cores - 1 ))" timeout -s TERM "$LIMIT" \
      python -u -m experiments.train "${args[@]}" --compile-cache "$CACHE" --quiet
    echo "$name: rc $?, wall $(( $(date +%s) - s )) s" ) >> "$OUT/parity-$name.log" 2>&1 &
  pids+=($!); core=$(( core + cores ))
done
for p in "${pids[@]}"; do wait "$p"; done
echo "all stopped at $(( $(date +%s) - t0 )) s" | tee -a "$OUT/parity.log"
for name in "${names[@]}"; do
  grep -v -i -e warp -e settotalmass "$OUT/parity-$name.log" | tail -3
  python3 - "$RUNS/$ENV-$name/metrics.jsonl" <<'PY'
import json, sys
try:
    rows = [json.loads(l) for l in open(sys.argv[1])]
except OSError:
    sys.exit(print("  no metrics yet"))
r = rows[-1]
print(f"  epoch {r['epoch']}, wall_s {r.get('wall_s', float('nan')):.0f}, adapt_return {r.get('adapt_return')}")
PY
done
for name in "${names[@]:1}"; do
  python3 -m experiments.parity "$RUNS/$ENV-${names[0]}" "$RUNS/$ENV-$name" --field matmul_precision,compute_dtype \
    --epochs "$EPOCHS" --out "$OUT/parity-$ENV-$name" 2>&1 | tail -14
done
tar czf "$OUT/parity-runs.tgz" $(ls -d $RUNS/$ENV-*/{metrics.jsonl,metrics.csv,config.json,summary.json} 2>/dev/null)
