"""Smoke training (MJX environments issue): every environment trains one `tiny` epoch through the real
trainer (collection with auto-reset, the fused update, Algorithm 2's evaluation: the program that
`experiments.train` compiles) without error, with finite losses, parameters and returns, and with the
environment-step count the schedule implies. The epochs run in tests/smoke_worker.py, started by
conftest.py (two processes) at the beginning of the session.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import SMOKE_ENVS, worker_results


pytestmark = pytest.mark.slow  # every MJX robot compiled in two background workers: minutes on a 2-core CPU


@pytest.fixture(scope="module")
def smoke_results(smoke_worker):
    results = {}
    for proc in smoke_worker:
        results.update(worker_results(proc, timeout=1500))
    return results


@pytest.mark.parametrize("name", SMOKE_ENVS)
def test_one_tiny_epoch_trains(smoke_results, name):
    res = smoke_results[name]
    assert "error" not in res, res.get("error")
    assert res["nonfinite"] is None, res["nonfinite"]
    row = res["row"]
    assert row["env_steps"] == res["expected_env_steps"]
    assert row["grad_steps"] == res["grad_steps"]
    for key in ("adapt_return", "adapt_return_std", "explore_return"):
        assert np.isfinite(row[key]), key
    for loss in res["losses"]:
        assert np.isfinite(row[f"loss/{loss}"]), loss
    assert row["evictions"] == 0


def test_every_registered_mjx_env_is_smoke_trained():
    from envs.mjx_base import MjxEnv
    from envs.registry import env_class, env_names

    from tests.test_metaworld import CLI_ENV, NAMES as METAWORLD_NAMES

    mjx_envs = {name for name in env_names() if issubclass(env_class(name), MjxEnv)}
    # MetaWorld's envs train one epoch through the CLI in tests/test_metaworld.py, beside their parity tests
    assert CLI_ENV in METAWORLD_NAMES and not set(SMOKE_ENVS) & set(METAWORLD_NAMES)
    assert sorted({n.partition(":")[0] for n in SMOKE_ENVS} | set(METAWORLD_NAMES)) == sorted(mjx_envs)


def test_fixed_newton_loop_trains_the_same_epoch(smoke_results):
    """newton_loop=fixed (config field) runs MJX's Newton loop as a loop of a known trip count with the while
    loop's results (envs/mjx_base.py): the whole tiny epoch's metrics row is the while loop's, value for value."""
    fixed, plain = smoke_results["cheetah-dir:fixed"], smoke_results["cheetah-dir"]
    assert "error" not in fixed and "error" not in plain, fixed.get("error") or plain.get("error")
    assert sorted(fixed["row"]) == sorted(plain["row"])
    different = {k: (fixed["row"][k], plain["row"][k]) for k in plain["row"] if fixed["row"][k] != plain["row"][k]}
    assert not different, different
