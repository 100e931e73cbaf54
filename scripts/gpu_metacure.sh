#!/usr/bin/env bash
# The cheetah-vel-sparse groups of experiments/suites/paper.toml (MetaCURE, GLOBEX-MetaCURE, GLOBEX, PEARL; 3 seeds
# each), side by side on one GPU (scripts/gpu_groups.sh: a fifth of the GPU's memory and a quarter of the CPU cores
# each at four groups). Call it again on the same warm machine to resume them; each call stops them by SIGTERM after
# LIMIT seconds, which checkpoints. At the end, the runs' metrics, configs and summaries go to $OUT/cvs.tgz.
#
#   bash scripts/gpu_metacure.sh                              # on the GPU machine, .whl carried
#   GROUPS_="metacure globex-metacure" bash scripts/gpu_metacure.sh   # some of them
set -u
names=""
for algo in ${GROUPS_:-metacure globex-metacure globex pearl}; do names="$names cheetah-vel-sparse-$algo"; done
GROUPS_=${names# } TGZ=cvs.tgz LOG=cvs exec bash scripts/gpu_groups.sh
