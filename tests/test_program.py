"""One compiled program for seeds and sweeps; determinism; vmapped seeds match solo runs."""

import jax
import numpy as np
import pytest

from globex_jax.run import Experiment, make_specs, parse_sweep
from tests.conftest import run_epochs, tiny_config

KEYS = ["adapt_return", "adapt_return_std", "explore_return", "env_steps", "grad_steps", "evictions"]


@pytest.fixture(scope="module")
def cfg_env():
    return tiny_config(grad_steps_per_epoch=20)


def test_epoch_compiles_once_for_seeds_and_sweep(cfg_env):
    cfg, env = cfg_env
    specs = make_specs([0, 1], parse_sweep(["lr_q=0.0003,0.001,0.003"]))
    exp = Experiment(cfg, specs, env)
    rows = run_epochs(exp, 2)  # Experiment.epoch runs under jax.transfer_guard("disallow")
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
    solo = {s: run_epochs(Experiment(cfg, make_specs([s], {}), env), 1) for s in (0, 1)}
    again = run_epochs(Experiment(cfg, make_specs([0], {}), env), 1)
    assert again == solo[0]  # identical, wall_s included (it is fixed here)
    both = run_epochs(Experiment(cfg, make_specs([0, 1], {}), env), 1)
    for row in both:
        ref = solo[row["seed"]][0]
        for k, v in ref.items():
            if isinstance(v, float):
                np.testing.assert_allclose(row[k], v, rtol=1e-4, atol=1e-5, err_msg=k)
            else:
                assert row[k] == v, k


def test_epoch_compiled_alongside_init_gives_the_same_states_and_run(cfg_env):
    """`init_state_compiling` (the CLI's fresh start) builds the programs `init_state` and `compile` build."""
    cfg, env = cfg_env
    exp, ref = (Experiment(cfg, make_specs([0, 1], {}), env) for _ in range(2))
    states, init_s = exp.init_state_compiling()
    assert exp._compiled is not None and exp.trace_count == 1
    assert 0 < init_s <= exp.startup_s and 0 < exp.lower_s < exp.compile_s <= exp.startup_s
    ref_states = ref.init_state()
    for a, b in zip(jax.tree.leaves(states), jax.tree.leaves(ref_states), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rows = []
    for e in range(2):
        states, m = exp.epoch(states, e)
        rows.extend(exp.rows(m, e, wall_s=0.0))
    assert exp.trace_count == 1  # the epoch compiled in the second thread is the one that ran
    ref_rows = []
    for e in range(2):
        ref_states, m = ref.epoch(ref_states, e)
        ref_rows.extend(ref.rows(m, e, wall_s=0.0))
    assert rows == ref_rows


def test_jitted_epoch_rejects_implicit_transfers(cfg_env):
    cfg, env = cfg_env
    exp = Experiment(cfg, make_specs([0], {}), env)
    states = exp.init_state()
    exp.compile(states)
    with pytest.raises(Exception, match="(?i)transfer"):
        with jax.transfer_guard("disallow"):
            exp._compiled(states, exp.hyper, np.int32(0))  # a host numpy scalar is an implicit transfer


def test_chained_evaluation_runs_beside_the_epochs_and_leaves_them_unchanged(cfg_env):
    """eval_belief=chain adds the chained protocol's metrics to every evaluation row; the epoch program, the
    training and the epoch's own (reset) evaluation are those of eval_belief=reset, bit for bit."""
    from globex_jax.run import CHAIN_KEYS

    cfg, env = cfg_env
    exps = {b: Experiment(cfg.replace(eval_belief=b), make_specs([0, 1], {}), env)
            for b in ("reset", "chain")}
    jaxprs = {b: str(jax.make_jaxpr(exp._epoch)(exp.abstract_state(), exp.hyper, np.int32(0)))
              for b, exp in exps.items()}
    assert jaxprs["reset"] == jaxprs["chain"]
    rows = {b: run_epochs(exp, 2) for b, exp in exps.items()}
    assert len(rows["chain"]) == len(rows["reset"]) == 4
    for reset, chain in zip(rows["reset"], rows["chain"]):
        assert set(CHAIN_KEYS) <= set(chain) and not set(CHAIN_KEYS) & set(reset)
        assert {k: v for k, v in chain.items() if k not in CHAIN_KEYS} == reset
        assert all(np.isfinite(chain[k]) for k in CHAIN_KEYS)
    mine = [r for r in rows["chain"] if r["seed"] == 1]
    finals = exps["chain"].finals(mine)
    assert finals["final_performance"] == finals["final_performance_chain"] == np.mean(
        [r["adapt_return_chain"] for r in mine])
    assert finals["final_performance_reset"] == np.mean([r["adapt_return"] for r in mine])
    assert finals["final_adapt_return_reset"] == mine[-1]["adapt_return"]
    assert exps["reset"].finals(mine) == dict(final_adapt_return=mine[-1]["adapt_return"],
                                              final_performance=finals["final_performance_reset"])


def _descendants(key, depth, width=8):
    """Every key `depth` levels or fewer below `key` by split (under threefry partitionable split(k, n)[i] ==
    fold_in(k, i) for any n, so indices below `width` cover every split into at most `width` keys)."""
    out, level = [], [key]
    for _ in range(depth):
        level = [jax.random.fold_in(k, i) for k in level for i in range(width)]
        out += level
    return {_key(k) for k in out}


def _key(k):
    """A raw uint32 key as a hashable tuple."""
    return tuple(np.asarray(k).tolist())


def test_task_bank_keys_are_a_stream_of_their_own():
    """The task banks, the run (init, collection, training) and the chained evaluation draw from siblings of one
    split of PRNGKey(seed), so no task-bank key is a key the run uses. The old derivation, fold_in(PRNGKey(seed),
    1), was init's collection key, and its train and test keys were training tasks 0 and 1's initial-episode
    keys."""
    from globex_jax.run import seed_keys

    assert jax.config.jax_threefry_partitionable  # the property the collisions came from
    seed = 0
    keys = seed_keys(seed)
    k_train, k_test = jax.random.split(keys.tasks)  # MetaEnv.task_banks
    bank_keys = {_key(k) for k in (keys.tasks, k_train, k_test)}
    # The collisions the issue named, now gone: init's collection key, and training tasks 0 and 1's initial
    # episode keys (init: k_params, k_collect, k_first, key = split(run, 4); per task split(k_collect, N)).
    k_collect = jax.random.split(keys.run, 4)[1]
    assert _key(keys.tasks) != _key(k_collect)
    initial = jax.random.split(k_collect, 3)
    assert {_key(initial[0]), _key(initial[1])}.isdisjoint({_key(k_train), _key(k_test)})
    # And none of them is any key the run or the chained evaluation can derive three splits deep.
    for stream in (keys.run, keys.chain):
        used = _descendants(stream, 3) | {_key(stream)}
        assert bank_keys.isdisjoint(used)
    # The same check catches the old derivation.
    old = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    assert _key(old) in _descendants(jax.random.PRNGKey(seed), 3)


def test_test_tasks_are_the_same_across_algorithms_sweeps_and_protocols_and_differ_from_training_tasks():
    seed = 3
    banks = []
    for algo, sweep, belief in (("globex", {}, "reset"), ("pearl", {}, "reset"),
                                ("globex", {"c_mi": [0.0, 0.5]}, "reset"), ("globex", {}, "chain")):
        cfg, env = tiny_config(algo=algo, num_test_tasks=4, eval_belief=belief)
        exp = Experiment(cfg, make_specs([seed], sweep), env)
        _, train, test = exp._init_args()
        for r in range(len(exp.specs)):  # every sweep member of the seed
            banks.append((np.asarray(train.goal[r]), np.asarray(test.goal[r])))
    for train, test in banks[1:]:
        np.testing.assert_array_equal(test, banks[0][1])
        np.testing.assert_array_equal(train, banks[0][0])
    train, test = banks[0]
    assert np.linalg.norm(train[:, None] - test[None], axis=-1).min() > 1e-3  # no test goal is a training goal
