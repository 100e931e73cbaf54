#!/usr/bin/env bash
# Builds the virtualenv that runs the native Meta-World environments, the reference of the reach and reach-wall
# parity tests (tests/test_metaworld.py, `native_metaworld`). metaworld pins mujoco==3.3.0, which cannot install
# beside the project's mujoco, so it lives outside the repository and the project's own environment:
# $METAWORLD_VENV, by default ~/.cache/globex-jax/metaworld-venv. The tests find it there (or at $METAWORLD_VENV)
# and are skipped, saying so, where it is absent.
#
#   bash scripts/metaworld_venv.sh          # build it (about a minute; needs PyPI)
#   bash scripts/metaworld_venv.sh --check  # print the versions it holds
set -euo pipefail
VENV="${METAWORLD_VENV:-$HOME/.cache/globex-jax/metaworld-venv}"
PY="${PYTHON:-python3}"
# The version whose assets are vendored in envs/assets/metaworld (its licence beside them).
METAWORLD_VERSION=3.1.1

if [ "${1:-}" != "--check" ]; then
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  # gymnasium imports packaging without declaring it
  "$VENV/bin/python" -m pip install -q "metaworld==$METAWORLD_VERSION" packaging
fi
"$VENV/bin/python" - <<'PY'
from importlib import metadata
import sys
names = ("metaworld", "mujoco", "gymnasium", "numpy", "scipy")
print("python", sys.version.split()[0], "|", ", ".join(f"{n} {metadata.version(n)}" for n in names))
PY
