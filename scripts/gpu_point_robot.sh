#!/usr/bin/env bash
# The point robots on one GPU: the KL-weight calibration (seeds 100-102), then GLOBEX against PEARL over seeds 0-4
# with the chosen weights on point-robot, point-robot-xy and sparse-point-robot. The point-robot runs use
# eval_belief=chain, which reports both protocols from one training run: its reset metrics are those of an
# eval_belief=reset run bit for bit (tests/test_trainer.py), so a second, reset run would repeat it.
#
#   bash scripts/gpu_point_robot.sh OUT_DIR                             # both phases
#   PHASE=calibrate bash scripts/gpu_point_robot.sh OUT_DIR             # the calibration alone
#   PHASE=compare BG=4 BP=1 bash scripts/gpu_point_robot.sh OUT_DIR     # the comparison alone, weights given
#
# Every group is one vmapped program (seeds x sweep values); the programs of a phase run side by side, each its
# own process. PRESET (cpu) and EPOCHS (the preset's) set the schedule (CAL_EPOCHS the calibration's alone),
# EXTRA adds flags to every run, LIMIT (s)
# bounds each phase: a run still going then gets SIGTERM, which checkpoints it, and a second call with the same
# RUNS on the same machine resumes it. The run directories (checkpoints only for the point-robot pair, for Fig. 3
# and the probe) come back as OUT_DIR/point-robot-runs.tar.gz.
set -u
OUT=${1:-${OUT:-runs/gpu}}; RUNS=${RUNS:-runs/pr}; PRESET=${PRESET:-cpu}; PHASE=${PHASE:-all}
mkdir -p "$OUT" "$RUNS"
source scripts/gpu_env.sh || exit 1
CACHE=$RUNS/xla-cache
epochs=(); [ -n "${EPOCHS:-}" ] && epochs=(--epochs "$EPOCHS")

train() {  # name, flags...: a fresh run, or a resume of a stopped one
  local name=$1; shift
  local dir=$RUNS/$name
  if [ -f "$dir/summary.json" ]; then echo "$name: done"; return; fi
  if ls "$dir/checkpoints" 2>/dev/null | grep -qE '^[0-9]+$'; then  # a complete checkpoint: resume from it
    cmd=(python3 -m experiments.train --resume "$dir" --compile-cache "$CACHE" --quiet)
  else
    cmd=(python3 -m experiments.train --preset "$PRESET" "${epochs[@]}" --out "$dir" --overwrite --compile-cache "$CACHE"
         --quiet ${EXTRA:-} "$@")
  fi
  local t0; t0=$(date +%s)
  timeout -s TERM "${LIMIT:-480}" "${cmd[@]}" > "$OUT/$name.log" 2>&1
  echo "$name: rc $? after $(( $(date +%s) - t0 )) s"
}

choose() {  # run dir, field: the value with the best mean over seeds of the last-10 mean
  python3 - "$RUNS/$1" "$2" <<'PY'
import json, sys, collections
runs = json.load(open(sys.argv[1] + "/summary.json"))["runs"]
by = collections.defaultdict(list)
for r in runs:
    by[r[sys.argv[2]]].append(r["final_performance"])
means = {v: sum(x) / len(x) for v, x in by.items()}
for v, m in sorted(means.items()):
    print(f"{sys.argv[1]}: {sys.argv[2]}={v:g}: last-10 mean over seeds {m:.3f}", file=sys.stderr)
print(f"{max(means, key=means.get):g}")
PY
}

if [ "$PHASE" != compare ]; then
  # CAL_EPOCHS shortens the calibration alone (on a CPU); the comparison keeps the preset's schedule.
  cal=(); [ -n "${CAL_EPOCHS:-}" ] && cal=(--epochs "$CAL_EPOCHS")
  train cal-globex --env point-robot --algo globex --seeds 100,101,102 --sweep beta_g,beta_l=0.01,1,4,10 "${cal[@]}" &
  train cal-pearl --env point-robot --algo pearl --seeds 100,101,102 --sweep beta_g=0.01,1,4,10 "${cal[@]}" &
  wait
  BG=$(choose cal-globex beta_g) || exit 1
  BP=$(choose cal-pearl beta_g) || exit 1
  tar -czf "$OUT/calibration-runs.tar.gz" --exclude=checkpoints "$RUNS/cal-globex" "$RUNS/cal-pearl"
fi
if [ "$PHASE" = calibrate ]; then echo "chosen: GLOBEX beta_g = beta_l = $BG; PEARL beta_g = $BP"; exit 0; fi
echo "chosen: GLOBEX beta_g = beta_l = $BG; PEARL beta_g = $BP" | tee "$OUT/chosen.txt"
S=0,1,2,3,4
for env in point-robot point-robot-xy sparse-point-robot; do
  belief=(); [ "$env" = point-robot ] && belief=(--set eval_belief=chain)
  train "globex-$env" --env "$env" --algo globex --seeds $S --set beta_g="$BG" --set beta_l="$BG" "${belief[@]}" &
  train "pearl-$env" --env "$env" --algo pearl --seeds $S --set beta_g="$BP" "${belief[@]}" &
done
wait
excl=(--exclude=xla-cache)
for d in "$RUNS"/*/; do
  n=$(basename "$d")
  case $n in globex-point-robot|pearl-point-robot) ;; *) excl+=(--exclude="$RUNS/$n/checkpoints") ;; esac
done
tar -czf "$OUT/point-robot-runs.tar.gz" "${excl[@]}" "$RUNS"/*-point-robot*
ls -la "$OUT"
