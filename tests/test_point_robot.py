import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.base import take_task
from envs.point_robot import PointRobot, SparsePointRobot
from envs.registry import make_env


def test_dynamics_clip_and_reward_after_move():
    env = PointRobot()
    task = take_task(env.sample_tasks(jax.random.PRNGKey(0), 3), 0)
    s = env.reset(jax.random.PRNGKey(1), task)
    np.testing.assert_array_equal(s.obs, [0.0, 0.0])
    s = env.step(s, jnp.array([3.0, -0.5]), task)  # the action is clipped to [-1, 1]
    np.testing.assert_allclose(s.obs, [0.1, -0.05], atol=1e-7)
    np.testing.assert_allclose(s.reward, -np.linalg.norm(np.array([0.1, -0.05]) - np.asarray(task.goal)), rtol=1e-6)
    for _ in range(100):  # the position is clipped to [-5, 5]
        s = env.step(s, jnp.array([1.0, 1.0]), task)
    np.testing.assert_allclose(s.obs, [5.0, 5.0])
    assert not bool(s.terminated)


def test_task_distributions_and_held_out_test_tasks():
    for env, hi in ((PointRobot(), 2 * np.pi), (SparsePointRobot(), np.pi)):
        train, test = env.task_banks(jax.random.PRNGKey(3), 80, 20)
        for bank in (train, test):
            g = np.asarray(bank.goal)
            np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0, rtol=1e-6)
            ang = np.mod(np.arctan2(g[:, 1], g[:, 0]), 2 * np.pi)
            assert ang.max() <= hi + 1e-5
        dists = np.linalg.norm(np.asarray(train.goal)[:, None] - np.asarray(test.goal)[None], axis=-1)
        assert dists.min() > 0.0, "a test task repeats a training task"


def test_sparse_reward_radius():
    env = SparsePointRobot()
    goal = jnp.array([1.0, 0.0])
    assert float(env.reward(jnp.array([0.85, 0.0]), goal)) == pytest.approx(0.85, rel=1e-6)
    assert float(env.reward(jnp.array([0.75, 0.0]), goal)) == 0.0


def test_registry_rejects_unknown_env():
    with pytest.raises(ValueError, match="unknown environment"):
        make_env("no-such-env")


def test_oracle_diagnostic_observes_the_goal_and_keeps_the_dynamics():
    oracle, plain = make_env("point-robot-oracle"), PointRobot()
    assert oracle.obs_size == 4
    task = take_task(oracle.sample_tasks(jax.random.PRNGKey(5), 3), 2)
    so, sp = oracle.reset(jax.random.PRNGKey(0), task), plain.reset(jax.random.PRNGKey(0), task)
    for a in ([0.5, -1.0], [1.0, 1.0], [-0.3, 0.2]):
        so, sp = oracle.step(so, jnp.array(a), task), plain.step(sp, jnp.array(a), task)
        np.testing.assert_array_equal(so.obs[:2], sp.obs)
        np.testing.assert_array_equal(so.obs[2:], task.goal)
        assert float(so.reward) == float(sp.reward)
