"""One compiled program for seeds and sweeps; determinism; vmapped seeds match solo runs."""

import jax
import numpy as np
import pytest

from globex_jax.run import Experiment, make_specs, parse_sweep
from tests.conftest import tiny_config

KEYS = ["adapt_return", "adapt_return_std", "explore_return", "env_steps", "grad_steps", "evictions"]


def _run(exp, epochs):
    states = exp.init_state()
    rows = []
    for e in range(epochs):
        states, m = exp.epoch(states, e)
        exp.check_finite(m, e)
        rows.extend(exp.rows(m, e, wall_s=0.0))
    return rows


@pytest.fixture(scope="module")
def cfg_env():
    return tiny_config(grad_steps_per_epoch=20)


def test_epoch_compiles_once_for_seeds_and_sweep(cfg_env):
    cfg, env = cfg_env
    specs = make_specs([0, 1], parse_sweep(["lr_q=0.0003,0.001,0.003"]))
    exp = Experiment(cfg, specs, env)
    rows = _run(exp, 2)  # Experiment.epoch runs under jax.transfer_guard("disallow")
    assert exp.trace_count == 1
    assert len(rows) == 2 * 6
    last = [r for r in rows if r["epoch"] == 2]
    assert {(r["seed"], r["lr_q"]) for r in last} == {(s, v) for s in (0, 1) for v in (0.0003, 0.001, 0.003)}
    # Sweep members share a seed's tasks and initial state, yet the swept value changes the result.
    q = {(r["seed"], r["lr_q"]): r["loss/q"] for r in last}
    assert q[(0, 0.0003)] != q[(0, 0.003)]
    assert q[(0, 0.0003)] != q[(1, 0.0003)]
    for r in last:
        assert set(KEYS) <= set(r) and {f"loss/{n}" for n in exp.trainer.loss_names()} <= set(r)


def test_same_seed_is_deterministic_and_vmapped_seeds_match_solo(cfg_env):
    cfg, env = cfg_env
    solo = {s: _run(Experiment(cfg, make_specs([s], {}), env), 1) for s in (0, 1)}
    again = _run(Experiment(cfg, make_specs([0], {}), env), 1)
    assert again == solo[0]  # identical, wall_s included (it is fixed here)
    both = _run(Experiment(cfg, make_specs([0, 1], {}), env), 1)
    for row in both:
        ref = solo[row["seed"]][0]
        for k, v in ref.items():
            if isinstance(v, float):
                np.testing.assert_allclose(row[k], v, rtol=1e-4, atol=1e-5, err_msg=k)
            else:
                assert row[k] == v, k


def test_jitted_epoch_rejects_implicit_transfers(cfg_env):
    cfg, env = cfg_env
    exp = Experiment(cfg, make_specs([0], {}), env)
    states = exp.init_state()
    exp.compile(states)
    with pytest.raises(Exception, match="(?i)transfer"):
        with jax.transfer_guard("disallow"):
            exp._compiled(states, exp.hyper, np.int32(0))  # a host numpy scalar is an implicit transfer
