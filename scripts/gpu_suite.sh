#!/usr/bin/env bash
# The GPU measurements of BENCHMARKS.md in as few long jobs as possible.
#
#   bash scripts/gpu_suite.sh envs     # env throughput at batch 64 and 1024 (BS=...), every MJX env
#   bash scripts/gpu_suite.sh curves   # cheetah-vel GLOBEX + PEARL, paper preset, EP epochs (default 20)
#   bash scripts/gpu_suite.sh combo    # both of the above in one job: the env programs compile while the
#                                      # training runs, and the timed env pass runs alone afterwards
#   bash scripts/gpu_suite.sh prefill  # combo without the timed env pass, which then runs alone as
#   bash scripts/gpu_suite.sh timed    # (the next call, on the same warm machine, so the cache is still there)
#   bash scripts/gpu_suite.sh autotune # train phase alone at 1 seed, compile and speed, with XLA's GEMM autotuner on
#                                      # (default) and off (--xla_gpu_autotune_level=0): is autotuning the ~50 s of
#                                      # the first compile in a process (BENCHMARKS.md, section 5)?
#   bash scripts/gpu_suite.sh trainer  # speed trainer on cheetah-vel: 1 seed fused (highest), 1 and 5 seeds
#                                      # (high), 5 and 20 seeds train phase only (highest); about 14 min in all
#                                      # (measured on an H100 at a98e17f: 1 seed fused + phases ~4 min,
#                                      # each unfused seed count ~3 min), so one call can't hold it; run its
#                                      # three steps as trainer1, trainer2 and trainer3, one call each
#   bash scripts/gpu_suite.sh profile  # where the train phase's GPU time goes (cheetah-vel paper, 1 seed, G steps,
#                                      # default 200): `speed profile`, its tables to $OUT/profile.md, the
#                                      # optimised HLO beside them
#   bash scripts/gpu_suite.sh variants # VARIANTS="NAME=DIR ...": the train phase (1 seed, compile and speed) of
#                                      # this tree with DIR's files copied over globex_jax/, one copy each in /tmp
#                                      # (each about 110-130 s on an H100: init 37-43 s, train compile 55-61 s)
#   bash scripts/gpu_suite.sh precision  # point-robot, PRESET (paper), 5 seeds vmapped, EPP epochs (default 50),
#                                      # matmul_precision highest and high side by side (learning, not timing)
#
# Results go to $OUT (default runs/gpu); training run dirs to $RUNS (default runs/, where --resume finds
# them on a machine that stays up). PRESET (default paper) picks the training preset. Time limits
# (seconds) are environment variables, so the whole job fits a fixed slot: PRE_LIMIT (parallel compile),
# ENVS_LIMIT (timed env pass), TLIM (training), L1-L4 (the trainer and autotune parts), PLIM (precision).
#
# Compiling one MJX scan program takes 13-30 s on an H100/H200 and the env benchmark has 17 per batch
# size, so the envs part compiles them first in one process per env, side by side, into a persistent
# compilation cache (those processes' timings are thrown away: they share the GPU), and only then runs
# the timed benchmark alone, reading every program from that cache.
set -u
PART=${1:?usage: gpu_suite.sh envs|curves|combo|prefill|timed|autotune|trainer|trainer1|trainer2|trainer3|profile|variants|precision}
OUT=${OUT:-runs/gpu}; RUNS=${RUNS:-runs}; mkdir -p "$OUT" "$RUNS"; OUT=$(cd "$OUT" && pwd)
export PYTHONUNBUFFERED=1
CACHE=${CACHE:-/tmp/globex-jax-cache}
ENVS=${ENVS:-"cheetah-vel cheetah-dir cheetah-vel-sparse ant-dir humanoid-dir hopper-rand-params walker-rand-params"}
BS=${BS:-64,1024}; EP=${EP:-20}
t0=$(date +%s)
since() { echo "[$1 at $(( $(date +%s) - t0 )) s]" | tee -a "$OUT/suite.log"; }
nvidia-smi -L 2>/dev/null | tee -a "$OUT/suite.log"

env_compile() {  # phase 1, in the background; sets pids
  pids=""
  for e in $ENVS; do
    JAX_COMPILATION_CACHE_DIR=$CACHE JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 XLA_PYTHON_CLIENT_PREALLOCATE=false \
      timeout "${PRE_LIMIT:-330}" python -u -m experiments.speed envs --envs "$e" --batch-sizes "$BS" \
      --steps 100 --repeats 1 --out '' > "/tmp/pre-$e.log" 2>&1 &
    pids="$pids $!"
  done
}
env_timed() {
  JAX_COMPILATION_CACHE_DIR=$CACHE JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 timeout "${ENVS_LIMIT:-240}" \
    python -u -m experiments.speed envs --envs "${ENVS// /,}" --batch-sizes "$BS" --steps 100 --repeats 5 --out "$OUT/bench-envs.md" \
    2>&1 | grep -v -i -e warp -e settotalmass | tee -a "$OUT/suite.log"
}
curves_start() {  # sets tpids
  tpids=""
  for a in globex pearl; do
    XLA_PYTHON_CLIENT_MEM_FRACTION=.3 timeout "${TLIM:-540}" python -u -m experiments.train --env cheetah-vel \
      --algo $a --preset "${PRESET:-paper}" --seeds 0 --epochs 200 --stop-after "$EP" --set checkpoint_every="${CKPT_EVERY:-5}" --out "$RUNS/cv-$a" --overwrite --quiet \
      > "$OUT/cv-$a.log" 2>&1 &
    tpids="$tpids $!"
  done
}
curves_collect() {  # the learning curves next to the logs; the run dirs (checkpoints: ~1 GB a seed) stay in $RUNS
  for a in globex pearl; do cp "$RUNS/cv-$a/metrics.jsonl" "$OUT/cv-$a.jsonl" 2>/dev/null; done
}

prefill() {  # the training curves, with the env programs compiling alongside into the cache
  curves_start; env_compile; wait $pids; since "env programs compiled"; wait $tpids; curves_collect
  since "training done"
}

speed_tool() {  # LIMIT LABEL TOOL ARGS...: one `experiments.speed TOOL` run, its output logged to $OUT/suite.log
  local limit=$1 label=$2; shift 2
  timeout "$limit" python -u -m experiments.speed "$@" 2>&1 | grep -v -i warp | tee -a "$OUT/suite.log"
  since "$label"
}
speed_trainer() {  # LIMIT LABEL ARGS...: one `speed trainer` run on cheetah-vel, its table appended to $OUT
  local limit=$1 label=$2; shift 2
  speed_tool "$limit" "$label" trainer --env cheetah-vel "$@" --out "$OUT/bench-trainer.md"
}

case $PART in
  envs) env_compile; wait $pids; since "env programs compiled"; env_timed; since "env pass done" ;;
  curves) curves_start; wait $tpids; curves_collect; since "training done" ;;
  prefill) prefill ;;
  timed) env_timed; since "env pass done" ;;
  combo) prefill; env_timed; since "env pass done" ;;
  trainer) bash "$0" trainer1; bash "$0" trainer2; bash "$0" trainer3 ;;
  trainer1) speed_trainer "${L1:-300}" "1 seed, highest" --seeds 1 --repeats 1 ;;
  trainer2) speed_trainer "${L2:-420}" "1 and 5 seeds, high" --seeds 1,5 --no-fused --repeats 1 \
              --set matmul_precision=high ;;
  trainer3) speed_trainer "${L3:-300}" "5 and 20 seeds, train phase" --seeds 5,20 --no-fused --phases train \
              --repeats 1 --set grad_steps_per_epoch=200 ;;
  profile)
    speed_tool "${LP:-200}" "profile of the train phase" profile --env "${PENV:-cheetah-vel}" \
      --preset "${PRESET:-paper}" --set grad_steps_per_epoch="${G:-200}" --repeats 2 \
      --trace-dir /tmp/globex-profile --top "${TOP:-40}" --out "$OUT/profile.md"
    cp /tmp/globex-profile/train.hlo.txt "$OUT/" 2>/dev/null ;;
  variants)
    for v in ${VARIANTS:?VARIANTS=\"NAME=DIR ...\"}; do
      name=${v%%=*}; dir=$(cd "${v#*=}" && pwd); copy=/tmp/globex-variant-$name
      rm -rf "$copy"; mkdir -p "$copy"; cp -r envs experiments globex_jax "$copy"/; cp -r "$dir"/. "$copy"/globex_jax/
      (cd "$copy" && speed_trainer "${L5:-200}" "variant $name: train phase" --seeds 1 --no-fused --phases train \
        --repeats 2 --set grad_steps_per_epoch="${G:-200}" ${VARGS:-})
    done ;;
  precision)
    ppids=""
    for prec in highest high; do
      XLA_PYTHON_CLIENT_MEM_FRACTION=.4 timeout "${PLIM:-480}" python -u -m experiments.train --env point-robot \
        --algo globex --preset "${PRESET:-paper}" --seeds 0,1,2,3,4 --epochs "${EPP:-50}" --set matmul_precision=$prec \
        --set eval_every=5 --out "$RUNS/pr-$prec" --overwrite --quiet > "$OUT/pr-$prec.log" 2>&1 &
      ppids="$ppids $!"
    done
    wait $ppids
    for prec in highest high; do cp "$RUNS/pr-$prec/metrics.jsonl" "$OUT/pr-$prec.jsonl" 2>/dev/null; done
    since "point-robot, 5 seeds, highest and high" ;;
  autotune)
    for flags in "" "--xla_gpu_autotune_level=0"; do
      XLA_FLAGS="$flags" speed_trainer "${L4:-150}" "train phase, XLA_FLAGS='$flags'" --seeds 1 --no-fused \
        --phases train --repeats 2
    done ;;
  *) echo "unknown part $PART; one of envs, curves, combo, prefill, timed, autotune, trainer, trainer1-3, profile, variants, precision" >&2; exit 2 ;;
esac
