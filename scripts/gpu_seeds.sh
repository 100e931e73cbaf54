#!/usr/bin/env bash
# On one GPU (.whl carried): the train phase of cheetah-vel's paper preset at several seed counts in the fast GPU
# setting, for the throughput-optimal seed count (`experiments.speed trainer --phases train`: ms a step for all
# seeds, so ms a seed-step is that over the count), then, if LIMIT leaves time, what a checkpoint costs at 5 seeds
# with host and device staging (`experiments.speed checkpoint`). Tables go to $OUT.
#
#   SEEDS=5,10,20,40 LIMIT=560 bash scripts/gpu_seeds.sh
# SEEDS: the seed counts (default 5,10,20,40); STEPS: gradient steps a timed phase (default 500); SWEEP_LIMIT: the
# sweep's own time limit in seconds (default 420); LIMIT: the whole script's (default 560).
set -u
t0=$(date +%s)
OUT=${OUT:-runs/gpu}; mkdir -p "$OUT"
source scripts/gpu_env.sh || exit 1
read -r -a FAST <<< "$GPU_FAST_SET"
timeout "${SWEEP_LIMIT:-420}" python -m experiments.speed trainer --env cheetah-vel --seeds "${SEEDS:-5,10,20,40}" \
  --phases train --no-fused --no-floor --repeats 2 --set grad_steps_per_epoch="${STEPS:-500}" "${FAST[@]}" \
  --out "$OUT/seeds-fast.md" 2>&1 | grep -v -i warn | tail -40
left=$(( ${LIMIT:-560} - ($(date +%s) - t0) ))
echo "sweep done at $(( $(date +%s) - t0 )) s; $left s left"
if [ "$left" -gt 150 ]; then
  timeout "$left" python -m experiments.speed checkpoint --env cheetah-vel --seeds 5 "${FAST[@]}" \
    --staging host,device --saves 2 --out "$OUT/checkpoint5.md" 2>&1 | grep -v -i warn | tail -25
fi
echo "done at $(( $(date +%s) - t0 )) s"
