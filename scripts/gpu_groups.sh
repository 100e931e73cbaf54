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
source scripts/gpu_lib.sh
SUITE=${SUITE:-experiments/suites/paper.toml}; LIMIT=${LIMIT:-520}; CACHE=${CACHE:-runs/xla-cache}
TGZ=${TGZ:-groups.tgz}; LOG=${LOG:-groups}
read -r -a groups <<< "${GROUPS_:?GROUPS_=\"NAME ...\": names of groups of $SUITE}"
N=${#groups[@]}; t0=$(date +%s); dirs=(); lines=()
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
  start_run "$g" "$OUT/$LOG-$g.log" "${args[@]}"
done
wait_runs
echo "all stopped at $(( $(date +%s) - t0 )) s" | tee -a "$OUT/$LOG.log"
for i in "${!groups[@]}"; do last_epoch "${groups[$i]}" "$OUT/$LOG-${groups[$i]}.log" "${dirs[$i]}"; done
pack_runs "$OUT/$TGZ" "${dirs[@]}"
