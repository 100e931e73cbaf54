#!/usr/bin/env bash
# Groups of a benchmark suite side by side on one GPU: one training process per group, each with an equal share of
# the GPU's memory and of the CPU cores, each the command `experiments.benchmark SUITE --group NAME --dry-run`
# prints for it (run, resume or restart; a finished group is skipped), so the suite and its report find the
# directories as their own. Call it again on the same warm machine to resume them (their run directories and the
# compilation cache stay under runs/); each call stops them by SIGTERM after LIMIT seconds, which checkpoints.
# At the end, each group's last epoch is printed and the groups' metrics, configs and summaries go to $OUT/$TGZ.
#
#   GROUPS_="reach-globex reach-pearl" bash scripts/gpu_groups.sh     # on the GPU machine, .whl carried
#   SUITE=experiments/suites/quick.toml NO_WHEELS=1 GROUPS_="..." bash scripts/gpu_groups.sh   # a check on a CPU
set -u
OUT=${OUT:-runs/gpu}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
source scripts/gpu_env.sh || exit 1
SUITE=${SUITE:-experiments/suites/paper.toml}; LIMIT=${LIMIT:-520}; CACHE=${CACHE:-runs/xla-cache}
TGZ=${TGZ:-groups.tgz}; LOG=${LOG:-groups}
read -r -a groups <<< "${GROUPS_:?GROUPS_=\"NAME ...\": names of groups of $SUITE}"
n=${#groups[@]}; share=$(python3 -c "print(round(0.9 / $n, 2))"); cores=$(( $(nproc) / n )); [ "$cores" -ge 1 ] || cores=1
t0=$(date +%s); pids=(); dirs=(); lines=(); core=0
for g in "${groups[@]}"; do  # every group's plan first: a bad name or a mismatched directory starts nothing
  line=$(python3 -m experiments.benchmark "$SUITE" --group "$g" --dry-run 2>"$OUT/$LOG-$g.err" | grep "^$g: ")
  [ -n "$line" ] || { echo "$g: refused: $(tail -1 "$OUT/$LOG-$g.err")" | tee -a "$OUT/$LOG.log"; exit 2; }
  lines+=("$line")
done
for i in "${!groups[@]}"; do
  g=${groups[$i]}; line=${lines[$i]}
  rest=${line#"$g: "}; action=${rest%% *}; dir=${rest#"$action "}; dir=${dir%%:*}; dirs+=("$dir")
  echo "$line" | tee -a "$OUT/$LOG.log"
  [ "$action" = skip ] && continue
  eval "args=(${rest#*: python })"  # the dry run's shlex-quoted command: -m experiments.train ...
  last=$(( core + cores - 1 )); [ "$last" -lt "$(nproc)" ] || last=$(( $(nproc) - 1 ))
  ( s=$(date +%s)
    XLA_PYTHON_CLIENT_MEM_FRACTION=$share taskset -c "$core-$last" timeout -s TERM "$LIMIT" \
      python -u "${args[@]}" --compile-cache "$CACHE" --quiet
    echo "$g: rc $?, wall $(( $(date +%s) - s )) s" ) >> "$OUT/$LOG-$g.log" 2>&1 &
  pids+=($!); core=$(( (core + cores) % $(nproc) ))
done
for p in "${pids[@]}"; do wait "$p"; done
echo "all stopped at $(( $(date +%s) - t0 )) s" | tee -a "$OUT/$LOG.log"
for i in "${!groups[@]}"; do
  g=${groups[$i]}; echo "$g:"
  [ -f "$OUT/$LOG-$g.log" ] && grep -v -i -e warp -e settotalmass "$OUT/$LOG-$g.log" | tail -3
  python3 - "${dirs[$i]}/metrics.jsonl" <<'PY'
import json, sys
try:
    rows = [json.loads(l) for l in open(sys.argv[1])]
except OSError:
    sys.exit(print("  no metrics yet"))
ev = [r for r in rows if r.get("adapt_return") is not None]
r = rows[-1]
last = {k: ev[-1].get(k) for k in ("adapt_return", "success_rate") if ev and ev[-1].get(k) is not None}
print(f"  epoch {r['epoch']}, wall_s {r.get('wall_s', float('nan')):.0f}; last evaluation {last}")
PY
done
files=(); for d in "${dirs[@]}"; do for f in metrics.jsonl metrics.csv config.json summary.json; do
  [ -f "$d/$f" ] && files+=("$d/$f"); done; done
[ ${#files[@]} -gt 0 ] && tar czf "$OUT/$TGZ" "${files[@]}"
true
