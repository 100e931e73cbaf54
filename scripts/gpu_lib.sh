# Sourced by the GPU scripts that run several training processes side by side on one GPU (gpu_groups.sh,
# gpu_parity.sh). Before the first start_run, the caller sets LIMIT (seconds before SIGTERM, which checkpoints),
# CACHE (the persistent compilation cache) and N (how many processes share the machine).
PIDS=(); NEXT_CORE=0

# start_run NAME LOGFILE ARGS...: `python -u ARGS... --compile-cache $CACHE --quiet` in the background, with 0.9 / N
# of the GPU's memory and the next nproc / N cores, stopped by SIGTERM after LIMIT seconds; its exit status and
# wall time go to LOGFILE after its output, and its pid to PIDS.
start_run() {
  local name=$1 log=$2; shift 2
  local share cores last
  share=$(python3 -c "print(round(0.9 / $N, 2))"); cores=$(( $(nproc) / N )); [ "$cores" -ge 1 ] || cores=1
  last=$(( NEXT_CORE + cores - 1 )); [ "$last" -lt "$(nproc)" ] || last=$(( $(nproc) - 1 ))
  ( s=$(date +%s)
    XLA_PYTHON_CLIENT_MEM_FRACTION=$share taskset -c "$NEXT_CORE-$last" timeout -s TERM "$LIMIT" \
      python -u "$@" --compile-cache "$CACHE" --quiet
    echo "$name: rc $?, wall $(( $(date +%s) - s )) s" ) >> "$log" 2>&1 &
  PIDS+=($!); NEXT_CORE=$(( (NEXT_CORE + cores) % $(nproc) ))
}

# wait_runs: wait for every process start_run started.
wait_runs() { local p; for p in "${PIDS[@]}"; do wait "$p"; done; }

# last_epoch NAME LOGFILE RUN_DIR: the tail of a process's log, then its run's last epoch, wall_s and evaluation
# (before the first epoch: the last phase of its progress.log).
last_epoch() {
  echo "$1:"
  [ -f "$2" ] && grep -v -i -e warp -e settotalmass "$2" | tail -3
  python3 - "$3" <<'PY'
import json, os, sys
try:  # metrics.jsonl has rows from the first evaluated epoch on (eval_every), and may be there but empty
    rows = [json.loads(l) for l in open(os.path.join(sys.argv[1], "metrics.jsonl"))]
except OSError:
    rows = []
if not rows:
    try:  # the trainer's phases (init, compile) with their times, --quiet too
        last = open(os.path.join(sys.argv[1], "progress.log")).read().splitlines()[-1]
    except (OSError, IndexError):
        last = "none logged"
    sys.exit(print(f"  no metrics yet; last phase: {last}"))
ev = [r for r in rows if r.get("adapt_return") is not None]
r = rows[-1]
last = {k: ev[-1].get(k) for k in ("adapt_return", "success_rate") if ev and ev[-1].get(k) is not None}
print(f"  epoch {r['epoch']}, wall_s {r.get('wall_s', float('nan')):.0f}; last evaluation {last}")
PY
}

# pack_runs TGZ RUN_DIR...: the runs' metrics, configs, summaries and phase logs into TGZ.
pack_runs() {
  local tgz=$1 d f files=(); shift
  for d in "$@"; do for f in metrics.jsonl metrics.csv config.json summary.json progress.log; do
    [ -f "$d/$f" ] && files+=("$d/$f"); done; done
  [ ${#files[@]} -eq 0 ] || tar czf "$tgz" "${files[@]}"
}
