#!/usr/bin/env bash
# One stretch of back-to-back calls on one warm GPU machine: the first call times lever rows (ROWS, as
# gpu_levers.sh: "dtype;XLA flags|..."; rollout and train phases at LEVER_SEEDS seeds), keeps the XLA flag set whose
# rollout + train time is the least (runs/xla_flags), then starts a whole run (gpu_wholerun.sh: RUN_NAME, GPU_SEEDS,
# GPU_SET) under those flags; each later call resumes that run under the same flags until it ends. Each call stops
# its run BUDGET seconds (570) after the call began (SIGTERM: the run checkpoints).
#
#   ROWS="bfloat16;|bfloat16;--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" RUN_NAME=cv1-bf16 \
#     GPU_SET="--set matmul_precision=high --set compute_dtype=bfloat16" bash scripts/gpu_stretch.sh   # every call
set -u
OUT=${OUT:-runs/gpu}; mkdir -p "$OUT" runs
S=$(date +%s)
source scripts/gpu_env.sh || exit 1
export NO_WHEELS=1
if [ ! -f runs/xla_flags ]; then
  NO_FLOOR=1 PHASES=rollout,train SEEDS=${LEVER_SEEDS:-1} LIMIT=${ROW_LIMIT:-130} ROWS="${ROWS:-bfloat16;}" \
    bash scripts/gpu_levers.sh "$OUT" > "$OUT/levers.log" 2>&1
  python3 - "$OUT" "${ROWS:-bfloat16;}" > runs/xla_flags <<'PY'
import os, sys
out, rows = sys.argv[1], sys.argv[2].split("|")
best = None
for i, row in enumerate(rows):
    path = os.path.join(out, f"levers-row{i}.md")
    if not os.path.exists(path):
        continue
    lines = [l for l in open(path) if l.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|\n").split("|")]
    vals = [c.strip() for c in lines[2].strip("|\n").split("|")]
    t = float(vals[head.index("rollout s")]) + float(vals[head.index("train s")])
    print(f"row {i} ({row}): rollout + train {t:.3f} s", file=sys.stderr)
    if best is None or t < best[0]:
        best = (t, row.split(";")[1])
print(best[1] if best else "")
PY
fi
export XLA_FLAGS=$(cat runs/xla_flags)
echo "whole run under XLA_FLAGS='$XLA_FLAGS'" | tee -a "$OUT/stretch.log"
CPU_JOBS=0 LIMIT=$(( ${BUDGET:-570} - ($(date +%s) - S) )) bash scripts/gpu_wholerun.sh
