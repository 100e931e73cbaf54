#!/usr/bin/env bash
# Download the cp312 manylinux wheels of constraints-py312-gpu.txt into .whl/ (ignored by git), for a GPU machine
# that has no package index: the packages its image lacks, at the lock's versions, and no jax or jaxlib.
# There: python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
plats=()
for p in manylinux_2_39_x86_64 manylinux_2_35_x86_64 manylinux_2_34_x86_64 manylinux_2_31_x86_64 \
         manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_24_x86_64 manylinux_2_17_x86_64 \
         manylinux2014_x86_64 manylinux1_x86_64 any; do
  plats+=(--platform "$p")
done
grep -E '^[A-Za-z0-9_.-]+==' constraints-py312-gpu.txt | while read -r req; do
  name=${req%%==*}
  if ! python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
       "${plats[@]}" -d .whl "$req" 2>/dev/null; then
    # a pure-Python package published only as an sdist (rliable): build its wheel here
    python3 -m pip wheel -q --no-deps -w .whl "$req"
  fi
  echo "$name"
done
du -sh .whl
