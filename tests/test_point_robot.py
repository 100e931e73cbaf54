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
    np.testing.assert_array_equal(s.physics, [0.0, 0.0])
    s = env.step(s, jnp.array([3.0, -0.5]), task)  # the action is clipped to [-1, 1]
    np.testing.assert_allclose(s.physics, [0.1, -0.05], atol=1e-7)
    np.testing.assert_allclose(s.reward, -np.linalg.norm(np.array([0.1, -0.05]) - np.asarray(task.goal)), rtol=1e-6)
    for _ in range(100):  # the position is clipped to [-5, 5]
        s = env.step(s, jnp.array([1.0, 1.0]), task)
    np.testing.assert_allclose(s.physics, [5.0, 5.0])
    assert not bool(s.terminated)


def _walk(env, task, actions):
    """The observations and rewards of an episode from reset: obs [1 + len(actions), obs_size], rewards."""
    s = env.reset(jax.random.PRNGKey(0), task)
    obs, rewards = [np.asarray(s.obs)], []
    for a in actions:
        s = env.step(s, jnp.array(a), task)
        obs.append(np.asarray(s.obs))
        rewards.append(float(s.reward))
    return np.stack(obs), np.array(rewards)


ACTIONS = ([0.5, -1.0], [1.0, 1.0], [-0.3, 0.2], [2.0, 0.0])


def _positions():
    """The positions the robot visits under ACTIONS, from the origin (the dynamics hold no task)."""
    pos, out = np.zeros(2), [np.zeros(2)]
    for a in ACTIONS:
        pos = np.clip(pos + 0.1 * np.clip(a, -1, 1), -5, 5)
        out.append(pos)
    return np.stack(out)


def test_point_robot_observes_position_and_distance_to_the_goal():
    """(x, y, d), d = ||p - g|| after the move and the distance from the start at reset (the authors' obs).
    The context tuple (s_{t-1}, a_{t-1}, r_{t-1}) then holds d_{t-1} and d_t = -r_{t-1}."""
    env = make_env("point-robot")
    assert env.obs_size == 3
    task = take_task(env.sample_tasks(jax.random.PRNGKey(5), 3), 1)
    obs, rewards = _walk(env, task, ACTIONS)
    pos = _positions()
    d = np.linalg.norm(pos - np.asarray(task.goal), axis=-1)
    np.testing.assert_allclose(obs[:, :2], pos, atol=1e-6)
    np.testing.assert_allclose(obs[:, 2], d, rtol=1e-6)
    assert obs[0, 2] == pytest.approx(1.0)  # the start is the origin, the goal on the unit circle
    np.testing.assert_allclose(obs[1:, 2], -rewards, rtol=1e-6)


def test_point_robot_xy_observes_the_position_only_and_keeps_the_task():
    xy, full = make_env("point-robot-xy"), make_env("point-robot")
    assert xy.obs_size == 2
    task = take_task(xy.sample_tasks(jax.random.PRNGKey(5), 3), 1)
    obs, rewards = _walk(xy, task, ACTIONS)
    obs_full, rewards_full = _walk(full, task, ACTIONS)
    np.testing.assert_array_equal(obs, obs_full[:, :2])
    np.testing.assert_array_equal(rewards, rewards_full)
    np.testing.assert_allclose(obs, _positions(), atol=1e-6)


def test_sparse_point_robot_observes_the_position_only():
    env = make_env("sparse-point-robot")
    assert env.obs_size == 2
    task = take_task(env.sample_tasks(jax.random.PRNGKey(5), 3), 1)
    obs, _ = _walk(env, task, ACTIONS)
    np.testing.assert_allclose(obs, _positions(), atol=1e-6)


@pytest.mark.parametrize("name", ["point-robot", "point-robot-xy", "sparse-point-robot", "point-robot-oracle"])
def test_plots_take_the_position_from_the_first_two_obs(name):
    env = make_env(name)
    task = take_task(env.sample_tasks(jax.random.PRNGKey(2), 2), 0)
    s = env.reset(jax.random.PRNGKey(0), task)
    for a in ACTIONS:
        s = env.step(s, jnp.array(a), task)
        np.testing.assert_array_equal(env.task_position(s), s.physics)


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
    assert oracle.obs_size == 5
    task = take_task(oracle.sample_tasks(jax.random.PRNGKey(5), 3), 2)
    obs, rewards = _walk(oracle, task, ACTIONS)
    obs_plain, rewards_plain = _walk(plain, task, ACTIONS)
    np.testing.assert_array_equal(obs[:, :3], obs_plain)  # (x, y, d), then (g_x, g_y)
    np.testing.assert_array_equal(obs[:, 3:], np.broadcast_to(task.goal, (len(obs), 2)))
    np.testing.assert_array_equal(rewards, rewards_plain)
