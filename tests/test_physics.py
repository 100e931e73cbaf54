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
