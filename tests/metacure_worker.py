"""Worker for tests/test_metacure_program.py: one tiny epoch of each MetaCURE-family algorithm on an MJX env, as a
script, so that its compiles run with the LLVM optimisation level the smoke workers use. Prints one JSON line per
algorithm: {algo: {"row": the epoch's metrics row, "expected_env_steps": ...}} or {algo: {"error": ...}}."""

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
from globex_jax.run import Experiment, RunSpec  # noqa: E402


def one_epoch(env_name: str, algo: str) -> dict:
    env = make_env(env_name)
    H = env.episode_length
    cfg = make_config(env_name, algo, "tiny", dict(epochs=1, exploration_episodes=1, grad_steps_per_epoch=2),
                      episode_length=H)
    exp = Experiment(cfg, [RunSpec(seed=0)], env=env)
    states, metrics = exp.epoch(exp.init_state(), 0)
    exp.check_finite(metrics, 0)
    (row,) = exp.rows(metrics, 0, wall_s=0.0)
    slot = lambda n: math.ceil(n / H)  # noqa: E731
    per_draw = 2 * cfg.explore_meta_episodes + slot(cfg.prior_steps) + slot(cfg.posterior_steps) + slot(
        cfg.extra_rl_steps)
    expected = (cfg.num_train_tasks * (cfg.explore_init_meta_episodes + slot(cfg.initial_steps))
                + cfg.tasks_per_epoch * per_draw) * H
    return dict(row=row, expected_env_steps=expected, losses=list(exp.trainer.loss_names()))


def main(env_name: str, algos: list[str]) -> None:
    for algo in algos:
        try:
            out = one_epoch(env_name, algo)
        except Exception:  # report, and go on with the next algorithm
            out = dict(error=traceback.format_exc()[-3000:])
        print(json.dumps({algo: out}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
