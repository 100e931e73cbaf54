"""Smoke training (issue 3): every MJX environment runs one `tiny` epoch through the real trainer.

The epoch is the same compiled program `experiments.train` runs: collection with auto-reset, the fused
update, and Algorithm 2's evaluation. It must finish without error and with finite losses, parameters and
returns, and count exactly the environment steps the schedule says. The `tiny` preset makes every phase
one episode slot long, so the cost is the MJX compile (about 20-60 s per robot on a 2-core CPU).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from globex_jax.run import Experiment, RunSpec
from tests.conftest import tiny_config

MJX_ENVS = (
    "cheetah-vel",
    "cheetah-dir",
    "cheetah-vel-sparse",
    "ant-dir",
    "humanoid-dir",
    "hopper-rand-params",
    "walker-rand-params",
)


@pytest.mark.parametrize("name", MJX_ENVS)
def test_one_tiny_epoch_trains(name):
    cfg, env = tiny_config(name, epochs=1, grad_steps_per_epoch=2)
    exp = Experiment(cfg, [RunSpec(seed=0, swept=())], env=env)
    states = exp.init_state()
    states, metrics = exp.epoch(states, 0)
    exp.check_finite(metrics, 0)  # raises NonFiniteError naming the loss
    (row,) = exp.rows(metrics, 0, wall_s=0.0)
    H = env.episode_length
    slot_steps = lambda steps: math.ceil(steps / H) * H  # noqa: E731
    expected = cfg.num_train_tasks * slot_steps(cfg.initial_steps) + cfg.tasks_per_epoch * (
        slot_steps(cfg.prior_steps) + slot_steps(cfg.posterior_steps)
    )
    assert row["env_steps"] == expected
    assert row["grad_steps"] == 2
    for key in ("adapt_return", "adapt_return_std", "explore_return"):
        assert np.isfinite(row[key]), key
    for loss in exp.trainer.loss_names():
        assert np.isfinite(row[f"loss/{loss}"]), loss
    assert row["evictions"] == 0
