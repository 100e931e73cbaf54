#!/usr/bin/env bash
# The cheetah-vel-sparse groups of experiments/suites/paper.toml (MetaCURE, GLOBEX-MetaCURE, GLOBEX, PEARL; 3 seeds
# each), side by side on one GPU: one training process per group, each with a fifth of the GPU's memory and a
# quarter of the CPU cores. Call it again on the same warm machine to resume them (their run directories and the
# compilation cache stay under runs/); each call stops them by SIGTERM after LIMIT seconds, which checkpoints.
# The commands are the ones `experiments.benchmark ... --dry-run` prints for those groups, so the suite finds the
# directories as its own. At the end, the runs' metrics, configs and summaries go to $OUT/cvs.tgz.
#
#   bash scripts/gpu_metacure.sh        # on the GPU machine, .whl carried
set -u
OUT=${OUT:-runs/gpu}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
source scripts/gpu_env.sh || exit 1
RUNS=runs/paper; CACHE=runs/xla-cache; LIMIT=${LIMIT:-520}; mkdir -p "$RUNS"
GROUPS_=${GROUPS_:-"metacure globex-metacure globex pearl"}
t0=$(date +%s)
pids=(); core=0
for algo in $GROUPS_; do
  dir=$RUNS/cheetah-vel-sparse-$algo
  if [ -d "$dir/checkpoints" ]; then
    args=(--resume "$dir")
  else
    args=(--env cheetah-vel-sparse --algo "$algo" --preset paper --seeds 0,1,2 --out "$dir" --set epochs=150
          --set eval_every=2 --overwrite)
  fi
  echo "$algo: python -m experiments.train ${args[*]}" | tee -a "$OUT/metacure.log"
  ( s=$(date +%s)
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.2 taskset -c "$core-$(( core + 3 ))" timeout -s TERM "$LIMIT" \
      python -u -m experiments.train "${args[@]}" --compile-cache "$CACHE" --quiet
    echo "$algo: rc $?, wall $(( $(date +%s) - s )) s" ) >> "$OUT/cvs-$algo.log" 2>&1 &
  pids+=($!); core=$(( core + 4 ))
done
for p in "${pids[@]}"; do wait "$p"; done
echo "all stopped at $(( $(date +%s) - t0 )) s" | tee -a "$OUT/metacure.log"
for algo in $GROUPS_; do
  grep -v -i -e warp -e settotalmass "$OUT/cvs-$algo.log" | tail -4
  python3 - "$RUNS/cheetah-vel-sparse-$algo/metrics.jsonl" <<'PY'
import json, sys
try:
    rows = [json.loads(l) for l in open(sys.argv[1])]
except OSError:
    sys.exit(print("no metrics yet"))
ev = [r for r in rows if r.get("adapt_return") is not None]
r = rows[-1]
print(f"  epoch {r['epoch']}, wall_s {r.get('wall_s', float('nan')):.0f}; last adapt_return", ev[-1]["adapt_return"] if ev else None)
PY
done
tar czf "$OUT/cvs.tgz" $(ls -d $RUNS/cheetah-vel-sparse-*/{metrics.jsonl,metrics.csv,config.json,summary.json} 2>/dev/null)
