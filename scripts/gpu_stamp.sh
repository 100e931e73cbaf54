#!/usr/bin/env bash
# Before a GPU call: write the checkout's commit (short hash, +dirty when tracked files differ) to
# .whl/SOURCE_COMMIT, which travels with the carried wheels. On the GPU machine the copy's git metadata is not the
# checkout's, so gpu_env.sh exports the stamp as GLOBEX_SOURCE_COMMIT and the speed tables and config.json
# (`git.source_commit`) name the commit the code came from.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
c=$(git rev-parse --short HEAD)
[ -z "$(git status --porcelain --untracked-files=no)" ] || c="$c+dirty"
echo "$c" > .whl/SOURCE_COMMIT
echo "stamped $c"
