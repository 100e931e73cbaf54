#!/usr/bin/env bash
# The point-robot calibration and comparison as one program per algorithm, for a GPU call too short for
# scripts/gpu_point_robot.sh's two phases: seeds 0-4 (the comparison) and 100-102 (the calibration) crossed with
# the KL weights 0.01, 1, 4, 10 (GLOBEX: beta_g = beta_l, tied; PEARL: beta_g), `cpu` preset, eval_belief=chain.
# The weight is chosen on seeds 100-102 alone; the comparison then reads seeds 0-4 at the
# chosen weight, so the choice never sees the seeds it is judged on.
#
#   LIMIT=210 bash scripts/gpu_point_robot_grid.sh OUT_DIR
#
# LIMIT (s) bounds each run: SIGTERM then checkpoints it and its metrics stand for the epochs done. The run
# directories, without checkpoints, come back as OUT_DIR/point-robot-grid.tar.gz.
set -u
OUT=${1:-${OUT:-runs/gpu}}; RUNS=${RUNS:-runs/prg}
mkdir -p "$OUT" "$RUNS"
source scripts/gpu_env.sh || exit 1
export XLA_PYTHON_CLIENT_MEM_FRACTION=.4
S=0,1,2,3,4,100,101,102
run() {  # name, flags...
  local name=$1; shift; local t0; t0=$(date +%s)
  timeout -s TERM "${LIMIT:-210}" python3 -m experiments.train --env point-robot --preset cpu --seeds $S \
    --set eval_belief=chain --out "$RUNS/$name" --overwrite --compile-cache "$RUNS/xla-cache" --quiet \
    ${EXTRA:-} "$@" > "$OUT/$name.log" 2>&1
  echo "$name: rc $? after $(( $(date +%s) - t0 )) s"
}
run globex --algo globex --sweep beta_g,beta_l=0.01,1,4,10 &
run pearl --algo pearl --sweep beta_g=0.01,1,4,10 &
wait
tar -czf "$OUT/point-robot-grid.tar.gz" --exclude=checkpoints --exclude=xla-cache "$RUNS"/globex "$RUNS"/pearl
ls -la "$OUT"
