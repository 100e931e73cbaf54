"""Smoke-training worker: one `tiny` epoch of the real trainer per environment, as a script.

`tests/test_smoke_training.py` asserts on its output. conftest.py starts it in a subprocess when the
session begins, so its MJX compiles (most of its cost) overlap the rest of the suite on the second core.
Prints one JSON line per environment: {name: {...}} with the epoch's metrics row, or the error.
"""

from __future__ import annotations

import json
import math
import os
import sys
import traceback

import jax

jax.config.update("jax_default_matmul_precision", "highest")
if "JAX_COMPILATION_CACHE_DIR" in os.environ:
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

from envs.registry import make_env  # noqa: E402
from globex_jax.config import make_config  # noqa: E402
from globex_jax.run import Experiment, NonFiniteError, RunSpec  # noqa: E402

GRAD_STEPS = 2


def one_epoch(name: str) -> dict:
    """name: an env, or ENV:fixed for that env with the config field newton_loop=fixed."""
    name, _, newton_loop = name.partition(":")
    newton_loop = newton_loop or "while"
    env = make_env(name, newton_loop)
    cfg = make_config(name, "globex", "tiny", dict(epochs=1, grad_steps_per_epoch=GRAD_STEPS,
                                                   newton_loop=newton_loop), episode_length=env.episode_length)
    exp = Experiment(cfg, [RunSpec(seed=0)], env=env)
    states = exp.init_state()
    states, metrics = exp.epoch(states, 0)
    try:
        exp.check_finite(metrics, 0)
        nonfinite = None
    except NonFiniteError as e:
        nonfinite = str(e)
    (row,) = exp.rows(metrics, 0, wall_s=0.0)
    H = env.episode_length
    slot = lambda steps: math.ceil(steps / H) * H  # noqa: E731
    expected = cfg.num_train_tasks * slot(cfg.initial_steps) + cfg.tasks_per_epoch * (
        slot(cfg.prior_steps) + slot(cfg.posterior_steps)
    )
    return dict(row=row, nonfinite=nonfinite, expected_env_steps=expected, grad_steps=GRAD_STEPS,
                losses=list(exp.trainer.loss_names()))


def main(names):
    for name in names:
        try:
            out = one_epoch(name)
        except Exception:  # report, and go on with the next environment
            out = dict(error=traceback.format_exc()[-3000:])
        print(json.dumps({name: out}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
