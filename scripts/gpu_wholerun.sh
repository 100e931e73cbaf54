#!/usr/bin/env bash
# One whole 200-epoch cheetah-vel run (paper preset, 1 seed, `highest` unless GPU_SET says otherwise) spread over
# several device calls, plus point-robot learning runs on the device's spare CPU cores while the GPU works.
#
#   STOP=60 bash scripts/gpu_wholerun.sh    # first call: fresh run, checkpoint and stop after epoch 60
#   STOP=145 bash scripts/gpu_wholerun.sh   # next call on the same warm machine: --resume to epoch 145
#   bash scripts/gpu_wholerun.sh            # last call: --resume to the end (epoch 200)
#
# RUN_NAME (cv-whole) names the GPU run's directory, GPU_ALGO (globex) its algorithm and GPU_SEEDS (0) its seeds;
# GPU_SET adds flags to a fresh GPU run (e.g. "--set matmul_precision=high"). GPU_ENV / GPU_PRESET (cheetah-vel / paper), GPU_CORES (0-5; every core when CPU_JOBS=0),
# CPU_CORE0 (6), CPU_CORES_ALL (one core list for every job), CPU_PRESET and CPU_EPOCHS change the defaults, for
# a check of the script on a small machine.
# The run dir and the persistent compilation cache live under $RUNS (ignored, kept between calls on a warm
# machine), so a resume reloads the compiled epoch instead of compiling it again. Each call logs the process's own
# wall time, so the whole run's time is the sum of the calls (summary.json's wall_s also sums them, less the
# gaps between calls).
#
# CPU side: CPU_JOBS (default 5) point-robot runs, JAX on the CPU, 2 cores each (taskset, cores 6-15), started
# CPU_DELAY seconds in (default 170 on a fresh run, after the GPU epoch has compiled, else 40) so that they never
# share cores with the GPU process (cores 0-5). They get SIGTERM when the GPU part ends, which checkpoints them,
# and the next call resumes them. Their curves are learning figures, not timings.
set -u
OUT=${OUT:-runs/gpu}; RUNS=${RUNS:-runs}; mkdir -p "$OUT" "$RUNS"; OUT=$(cd "$OUT" && pwd)
export PYTHONUNBUFFERED=1
RUN=$RUNS/${RUN_NAME:-cv-whole}; CACHE=$RUNS/xla-cache; LIMIT=${LIMIT:-540}
# the GPU process gets cores 0-5 beside the CPU jobs, and every core without them (CPU_JOBS=0: XLA's compile uses them)
if [ "${CPU_JOBS:-5}" -gt 0 ]; then GPU_CORES=${GPU_CORES:-0-5}; else GPU_CORES=${GPU_CORES:-0-$(( $(nproc) - 1 ))}; fi
CPU_CORE0=${CPU_CORE0:-6}; GPU_ENV=${GPU_ENV:-cheetah-vel}; GPU_PRESET=${GPU_PRESET:-paper}
t0=$(date +%s)
since() { echo "[$1 at $(( $(date +%s) - t0 )) s]" | tee -a "$OUT/wholerun.log"; }
nvidia-smi -L 2>/dev/null | tee -a "$OUT/wholerun.log"
nproc | sed 's/^/cpus: /' | tee -a "$OUT/wholerun.log"

stop_flag=(); [ -n "${STOP:-}" ] && stop_flag=(--stop-after "$STOP")
if [ -d "$RUN/checkpoints" ]; then
  gpu_cmd=(python -u -m experiments.train --resume "$RUN" "${stop_flag[@]}" --compile-cache "$CACHE" --quiet)
  delay=${CPU_DELAY:-40}
else
  gpu_cmd=(python -u -m experiments.train --env "$GPU_ENV" --algo "${GPU_ALGO:-globex}" --preset "$GPU_PRESET" --seeds "${GPU_SEEDS:-0}" --out "$RUN"
           --overwrite ${GPU_SET:-} "${stop_flag[@]}" --compile-cache "$CACHE" --quiet)
  delay=${CPU_DELAY:-170}
fi
echo "gpu: ${gpu_cmd[*]}" | tee -a "$OUT/wholerun.log"
( s=$(date +%s); taskset -c "$GPU_CORES" timeout -s TERM "$LIMIT" "${gpu_cmd[@]}"; rc=$?
  echo "gpu process: rc $rc, wall $(( $(date +%s) - s )) s" ) > "$OUT/cv-whole.log" 2>&1 &
gpid=$!

# point-robot jobs: name|cores|flags (the base is the cpu preset with the paper's meta_batch 16 and a batch of 32)
B="--env point-robot --preset ${CPU_PRESET:-cpu} --epochs ${CPU_EPOCHS:-400} --set meta_batch=16 --set batch_size=32 --set eval_every=5"
JOBS=(
  "B|2|--algo globex --seeds 0,1,2 $B"
  "Bbeta3|2|--algo globex --seeds 0,1,2 $B --set beta_g=3"
  "Bbeta10|2|--algo globex --seeds 0,1,2 $B --set beta_g=10"
  "Bbeta30|2|--algo globex --seeds 0,1,2 $B --set beta_g=30"
  "Bpearl|2|--algo pearl --seeds 0,1,2 $B"
)
cpids=()
if [ "${CPU_JOBS:-5}" -gt 0 ]; then
  sleep "$delay"
  c0=$CPU_CORE0
  for i in $(seq 0 $(( ${CPU_JOBS:-5} - 1 ))); do
    IFS='|' read -r name ncores flags <<< "${JOBS[$i]}"; dir=$RUNS/pr-$name
    cores=$c0-$(( c0 + ncores - 1 )); [ -n "${CPU_CORES_ALL:-}" ] && cores=$CPU_CORES_ALL; c0=$(( c0 + ncores ))
    if [ -d "$dir/checkpoints" ]; then args=(--resume "$dir"); else args=($flags --out "$dir" --overwrite); fi
    JAX_PLATFORMS=cpu taskset -c "$cores" python -u -m experiments.train "${args[@]}" \
      --compile-cache "$RUNS/xla-cpu" --quiet >> "$OUT/pr-$name.log" 2>&1 &
    cpids+=($!)
  done
  since "cpu jobs started"
fi
wait $gpid; since "gpu part done"
for p in "${cpids[@]}"; do kill -TERM "$p" 2>/dev/null; done
for p in "${cpids[@]}"; do wait "$p"; done; since "cpu jobs checkpointed"
cp "$RUN"/metrics.jsonl "$RUN"/config.json "$OUT"/ 2>/dev/null
cp "$RUN"/summary.json "$RUN"/*.png "$OUT"/ 2>/dev/null
for d in "$RUNS"/pr-*; do [ -f "$d/metrics.jsonl" ] && cp "$d/metrics.jsonl" "$OUT/$(basename "$d").jsonl"; done
# where each point-robot run stands: experiments.probe on its latest checkpoint, side by side on the CPU
ppids=()
for d in "$RUNS"/pr-*; do
  [ -d "$d/checkpoints" ] || continue
  JAX_PLATFORMS=cpu timeout 120 python -m experiments.probe "$d" --repeats 3 > "$OUT/probe-$(basename "$d").md" 2>&1 &
  ppids+=($!)
done
for p in "${ppids[@]}"; do wait "$p"; done; since "probes done"
python - "$RUN/metrics.jsonl" <<'EOF' | tee -a "$OUT/wholerun.log"
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
for r in rows[-3:]:
    print(f"epoch {r['epoch']}: adapt_return {r['adapt_return']:.1f}, wall_s {r['wall_s']:.1f}")
EOF
since "done"
