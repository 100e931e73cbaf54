#!/usr/bin/env bash
# One training process that outlives the device call which starts it, so that a whole run is one process (one
# init, one compile, no stop-and-resume) over several back-to-back calls on the same warm machine. A call's
# ordinary processes are ended when it returns; one started in a new process session (setsid) runs on until the
# machine goes back, which it does when no call follows within its idle time: keep the calls back to back.
#
#   source scripts/gpu_env.sh && RUN_NAME=cv5 bash scripts/gpu_detached.sh start --env cheetah-vel --algo globex \
#     --preset paper --seeds 0,1,2,3,4 --set matmul_precision=high ...    # first call: starts it, then waits
#   RUN_NAME=cv5 bash scripts/gpu_detached.sh wait                          # each next call: waits on it
#
# start ARGS: `python -u -m experiments.train ARGS --out $RUNS/$RUN_NAME --overwrite --compile-cache
# $RUNS/xla-cache --quiet` in a new session (stdout and stderr to $RUNS/$RUN_NAME.log), then as `wait`.
# wait: until the process ends or WAIT seconds (540) have passed, printing its last metrics row every PRINT
# seconds (60); the run's metrics.jsonl, config.json, progress.log and log go to $OUT each call, and once it has
# ended its exit status, summary.json and plots too. Exit status: the process's once it has ended (0: the run
# finished), 3 while it still runs.
# stop: SIGTERM to the process (it checkpoints after the epoch in flight; `experiments.train --resume` goes on),
# then as `wait`.
set -u
OUT=${OUT:-runs/gpu}; RUNS=${RUNS:-runs}; mkdir -p "$OUT" "$RUNS"
RUN=$RUNS/${RUN_NAME:-detached}; PIDFILE=$RUN.pid; RCFILE=$RUN.rc; LOG=$RUN.log
WAIT=${WAIT:-540}; PRINT=${PRINT:-60}
cmd=${1:-}; shift || true

alive() { [ -f "$PIDFILE" ] && kill -0 "$(cat "$PIDFILE")" 2>/dev/null; }

last_row() {  # the run's last metrics row: epoch, adapt_return and the run's wall_s so far
  python3 - "$RUN/metrics.jsonl" "$RUN/progress.log" <<'PY'
import json, sys
try:
    rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
except OSError:
    rows = []
if rows:
    r = rows[-1]
    print(f"epoch {r['epoch']}: adapt_return {r['adapt_return']:.2f}, wall_s {r['wall_s']:.1f}")
else:
    try:
        print("no epoch yet:", open(sys.argv[2]).read().splitlines()[-1])
    except (OSError, IndexError):
        print("no epoch yet")
PY
}

case "$cmd" in
  start)
    if alive; then echo "$RUN: a process is running already (pid $(cat "$PIDFILE"))"; exit 2; fi
    rm -f "$RCFILE"
    # the exit status is written by the session's own shell, which outlives this call with it
    setsid bash -c 'python -u -m experiments.train "$@" > "$0.log" 2>&1 < /dev/null; echo $? > "$0.rc"' \
      "$RUN" "$@" --out "$RUN" --overwrite --compile-cache "$RUNS/xla-cache" --quiet > /dev/null 2>&1 < /dev/null &
    # (no stdio shared with the call: a pipe the call's output goes through would stay open until the run ends)
    echo $! > "$PIDFILE"
    echo "started pid $(cat "$PIDFILE"): python -u -m experiments.train $* --out $RUN --overwrite" \
      "--compile-cache $RUNS/xla-cache --quiet"
    ;;
  stop)  # to python, the session shell's child (the shell itself stays, to write the exit status)
    alive && pkill -TERM -P "$(cat "$PIDFILE")" && echo "SIGTERM sent"
    ;;
  wait) ;;
  *) echo "usage: gpu_detached.sh start ARGS... | wait | stop" >&2; exit 2 ;;
esac

t0=$(date +%s); next=$PRINT; shown=-1  # shown: when the last row was printed
report() { shown=$(( $(date +%s) - t0 )); echo "[$shown s] $(last_row)"; }
while alive && [ $(( $(date +%s) - t0 )) -lt "$WAIT" ]; do
  sleep 5
  if alive && [ $(( $(date +%s) - t0 )) -ge "$next" ]; then report; next=$(( next + PRINT )); fi
done
[ "$shown" -eq $(( $(date +%s) - t0 )) ] || report
# the rows and the log so far come back with every call, so a machine lost mid-run still leaves the epochs run
cp "$RUN"/metrics.jsonl "$RUN"/config.json "$RUN"/progress.log "$OUT"/ 2>/dev/null
cp "$LOG" "$OUT"/ 2>/dev/null
if alive; then echo "still running (pid $(cat "$PIDFILE"))"; exit 3; fi
rc=$(cat "$RCFILE" 2>/dev/null || echo "unknown")
echo "process ended: rc $rc"; grep -v -i -e warn "$LOG" | tail -5
cp "$RUN"/summary.json "$OUT"/ 2>/dev/null
cp "$RUN"/*.png "$OUT"/ 2>/dev/null
[ "$rc" = 0 ]
