#!/usr/bin/env bash
# The point-robot KL calibration and the five-seed comparison on all three point robots, for one GPU call:
# per env and algorithm one program over seeds 0-4 (the comparison) and 100-102 (the calibration), crossed with
# the KL weights 0.01, 1, 4, 10 (GLOBEX: beta_g = beta_l, tied; PEARL: beta_g); `cpu` preset, eval_belief=chain,
# so every evaluation epoch reports both protocols (chain, and reset as the `_reset` keys) from the same
# parameters. The weight is chosen on seeds 100-102 alone (`python -m experiments.calibrate RUN_DIR... --field beta_g`); the comparison then
# reads seeds 0-4 at the chosen weight, so the choice never sees the seeds it is judged on.
#
#   LIMIT=540 ENVS="point-robot point-robot-xy sparse-point-robot" bash scripts/gpu_point_robots.sh OUT_DIR
#
# LIMIT (s) bounds each program: SIGTERM then checkpoints it and its metrics stand for the epochs done (the
# metrics say how many). The run directories, without checkpoints, come back as OUT_DIR/point-robots.tar.gz.
set -u
OUT=${1:-${OUT:-runs/gpu}}; RUNS=${RUNS:-runs/prs}
ENVS=${ENVS:-point-robot point-robot-xy sparse-point-robot}
mkdir -p "$OUT" "$RUNS"
source scripts/gpu_env.sh || exit 1
n=0; for _ in $ENVS; do n=$((n + 2)); done
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $n, 3))")
S=0,1,2,3,4,100,101,102
run() {  # env, algo, flags...
  local env=$1 algo=$2; shift 2; local t0; t0=$(date +%s)
  timeout -s TERM "${LIMIT:-540}" python3 -m experiments.train --env "$env" --algo "$algo" --preset cpu --seeds $S \
    --set eval_belief=chain --out "$RUNS/$env-$algo" --overwrite --compile-cache "$RUNS/xla-cache" --quiet \
    ${EXTRA:-} "$@" > "$OUT/$env-$algo.log" 2>&1
  echo "$env $algo: rc $? after $(( $(date +%s) - t0 )) s"
}
for env in $ENVS; do
  run "$env" globex --sweep beta_g,beta_l=0.01,1,4,10 &
  run "$env" pearl --sweep beta_g=0.01,1,4,10 &
done
wait
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv 2>/dev/null
tar -czf "$OUT/point-robots.tar.gz" --exclude=checkpoints --exclude=xla-cache -C "$RUNS" .
ls -la "$OUT"
