"""experiments.physics: the settings it compares and the statistics it computes (no MJX compile).

The rewards it scores native-MuJoCo episodes with must be the tasks' own: they are checked here against
SPEC section 5's formulas as tests/test_envs_mjx.py writes them out, on the same recorded states.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from envs.base import take_task
from envs.registry import make_env
from experiments import physics
from tests.test_envs_mjx import spec_reward_done, task_params


def _eulerdamp(m):
    return not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP


def test_settings_keep_the_reference_but_iterations():
    from envs.mjx_base import XML_SOLVER, load_mj_model

    label, opts, draw = physics.parse_setting("ref")
    assert opts == XML_SOLVER and draw is None
    assert physics.parse_setting("ref+1e-7#3")[1:] == (XML_SOLVER, 3)
    ref = load_mj_model("walker2d.xml", XML_SOLVER)
    m = load_mj_model("walker2d.xml", physics.parse_setting("2,8")[1])
    assert (m.opt.iterations, m.opt.ls_iterations) == (2, 8)
    assert _eulerdamp(m) and _eulerdamp(ref) and m.opt.solver == ref.opt.solver
    m = load_mj_model("walker2d.xml", physics.parse_setting("1,ref")[1])
    assert (m.opt.iterations, m.opt.ls_iterations) == (1, ref.opt.ls_iterations)
    assert not _eulerdamp(load_mj_model("walker2d.xml", physics.parse_setting("1,8,noeuler")[1]))
    with pytest.raises(ValueError):
        physics.parse_setting("1,8,on")
    grid = physics.default_settings(8, 2)
    assert grid[:3] == ["ref", "ref+1e-7#0", "ref+1e-7#1"] and "4,8" in grid and "ref,4" in grid
    assert not any(s.endswith(",ref") and s.startswith("ref") for s in grid)  # ref,ref is the reference


def test_perturbation_is_1e_7():
    q, v = np.zeros((3, 4)), np.ones((3, 5))
    pq, pv = physics.perturb(q, v, 0, 0)
    assert 0 < np.abs(pq - q).max() <= 1e-7 and 0 < np.abs(pv - v).max() <= 1e-7
    assert not np.array_equal(physics.perturb(q, v, 0, 1)[0], pq)  # draws differ


def test_episode_ends_at_first_termination():
    class Env:
        episode_length = 4

    rewards = np.array([[1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0]])
    done = np.array([[False, True, False, True], [False, False, False, False]])
    velocity = np.array([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0]])
    s = physics.episode_stats(Env(), rewards, done, velocity, np.zeros(2, int))
    np.testing.assert_array_equal(s["returns"], [3.0, 4.0])  # the terminating step counts, later ones do not
    np.testing.assert_array_equal(s["lengths"], [2, 4])
    np.testing.assert_array_equal(s["velocity"], [1.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(s["full_returns"], [10.0, 4.0])


@pytest.mark.parametrize("name", ["cheetah-vel", "cheetah-dir", "ant-dir", "humanoid-dir", "hopper-rand-params"])
def test_native_episodes_score_the_spec_reward(name):
    env = make_env(name)
    n, steps = 2, 6
    qpos, qvel, actions, tasks = physics.episode_inputs(env, n, seed=0)
    actions = actions[:, :steps]
    snaps, warnings = physics.run_native(env, env.solver, qpos, qvel, actions, tasks)
    rewards, done = physics.reward_fn(env)(snaps, actions, tasks)
    assert rewards.shape == (n, steps) and not warnings.any()
    for e in range(n):
        task = take_task(tasks, e)
        S = {f: snaps[f][e] for f in physics.SNAP_FIELDS}
        mass = env.task_mj_model(task).body_mass
        for t in range(1, steps + 1):
            want, want_done = spec_reward_done(name, S, t, actions[e, t - 1], task_params(env, task), mass)
            assert rewards[e, t - 1] == pytest.approx(want, rel=1e-4, abs=1e-3), (e, t)
            assert bool(done[e, t - 1]) == want_done
    v = physics.forward_velocity(env, snaps)
    if name.startswith("cheetah") or name.endswith("rand-params"):
        np.testing.assert_allclose(v, np.diff(snaps["qpos"][:, :, 0], axis=1) / env.dt)
    assert v.shape == (n, steps) and np.isfinite(v).all()


def test_sawyer_rows_score_the_reference_and_refuse_an_unstable_set():
    """The Sawyer arm's check (native MuJoCo, Meta-World's reset and mocap control): the reference matches
    itself exactly, a start moved by 1e-7 strays a little, and one Newton iteration (unstable) fails."""
    env = make_env("reach")
    tasks, rand_vecs, actions = physics.sawyer_inputs(env, 4, seed=0)
    assert actions.shape == (4, env.episode_length, 4) and rand_vecs.shape == (4, 6)
    assert np.abs(actions).max() <= 1.0
    np.testing.assert_array_equal(rand_vecs[:, 3:], np.asarray(tasks.goal, np.float64))
    seen = []
    rows = physics.sawyer_rows("sawyer-reach", ["ref", "ref+1e-7", "1,4"], 4, 0, [], seen.append)
    assert seen == rows and [r["setting"] for r in rows] == ["ref", "ref+1e-7", "1,4"]
    ref, moved, one = rows
    assert ref["passed"] and ref["hand_stray_max"] == 0.0 and ref["diff"] == 0.0
    assert ref["success_rate"] > 0, "no episode reached the goal: the success rate went unchecked"
    assert ref["mean_length"] == env.episode_length  # never terminates
    assert moved["passed"] and 0.0 < moved["hand_stray_max"] < 1e-2
    assert moved["success_rate"] == ref["success_rate"]
    assert not one["passed"] and one["unstable_episodes"] > 0
    table = physics.sawyer_table(rows)
    assert table.count("\n") == 2 + len(rows) - 1 and "FAIL" in table


def test_sawyer_refuses_what_it_cannot_run():
    with pytest.raises(ValueError, match="unperturbed"):
        physics.sawyer_rows("sawyer-reach", ["ref"], 2, 0, ["ref+1e-7"], lambda r: None)
    with pytest.raises(SystemExit):
        physics.main(["--robots", "sawyer-reach", "--parity", "--settings", "ref"])
    with pytest.raises(SystemExit):  # every row is compared with the reference: it must come first
        physics.main(["--robots", "sawyer-reach", "--settings", "8,8;ref"])


def test_niter_refuses_bad_input_before_compiling(capsys):
    for argv in (["--niter", "--robots", "cheetah", "--actions", "uniform,spin"],
                 ["--niter", "--robots", "sawyer-reach"],
                 ["--niter", "--robots", "cheetah", "--batch", "0"]):
        with pytest.raises(SystemExit) as e:
            physics.main(argv)
        assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown spin" in err and "mocap" in err and "at least 1" in err


@pytest.mark.slow
def test_niter_counts_each_episodes_newton_iterations():
    """The counter gets one count per episode and physics step, each within [1, iterations]; the batch's max
    bounds every episode's; 1 iteration runs no loop; MJX's solver module is left as it was."""
    import jax
    import mujoco.mjx._src.solver as solver_module

    rows = physics.solver_trips("cheetah", ["default", "1,4"], 3, 2, ["uniform", "zero"], 1, lambda r: None)
    assert solver_module.jax is jax
    by = {(r["setting"], r["actions"]): r for r in rows}
    for actions in ("uniform", "zero"):
        r = by["default", actions]
        assert r["iterations"] == 4 and r["frames"] == 5
        assert sum(r["niter_counts"]) == 2 * 5 * 3 and r["niter_counts"][0] == 0  # every step iterates
        assert 1 <= r["niter_mean"] <= r["batch_max_mean"] <= 4
        assert 0 <= r["niter_at_cap"] <= r["batch_at_cap"] <= 1
        assert r["ms_per_step"] > 0
        one = by["1,4", actions]
        assert one["niter_mean"] == one["batch_max_mean"] == 1.0 and one["batch_at_cap"] == 1.0
    table = physics.trips_table(rows)
    assert table.count("\n") == 1 + len(rows)
