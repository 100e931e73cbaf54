"""Point-robot meta-tasks in pure JAX (SPEC section 5).

The robot starts at the origin; each step moves it by 0.1 * clip(a, -1, 1) and
clips the position to [-5, 5]. The reward is computed after the move. The
observation is the position alone: the authors' code also gave the distance to
the goal, which leaks the reward into the state [dev].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.base import EnvState, MetaEnv


@struct.dataclass
class GoalTask:
    goal: jax.Array  # [2] (a bank: [task, 2])


class PointRobot(MetaEnv):
    """Dense reward -||p - g||, goal at angle U[0, 2pi) on the unit circle, H = 20."""

    name = "point-robot"
    obs_size = 2
    action_size = 2
    episode_length = 20
    can_terminate = False
    max_angle = 2.0 * jnp.pi

    def sample_tasks(self, key, n):
        angle = jax.random.uniform(key, (n,), minval=0.0, maxval=self.max_angle)
        return GoalTask(goal=jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1))

    def reset(self, key, task):
        del key  # the robot always starts at the origin
        pos = jnp.zeros(2)
        return EnvState(obs=pos, reward=jnp.zeros(()), terminated=jnp.zeros((), bool), physics=pos)

    def reward(self, pos, goal):
        return -jnp.linalg.norm(pos - goal, axis=-1)

    def step(self, state, action, task):
        pos = jnp.clip(state.physics + 0.1 * jnp.clip(action, -1.0, 1.0), -5.0, 5.0)
        return EnvState(
            obs=pos,
            reward=self.reward(pos, task.goal),
            terminated=jnp.zeros((), bool),
            physics=pos,
        )


class SparsePointRobot(PointRobot):
    """Goal angle U[0, pi); reward 1 - ||p - g|| inside radius 0.2, else 0 (oyster's radius)."""

    name = "sparse-point-robot"
    max_angle = jnp.pi
    goal_radius = 0.2

    def reward(self, pos, goal):
        dist = jnp.linalg.norm(pos - goal, axis=-1)
        return jnp.where(dist <= self.goal_radius, 1.0 - dist, 0.0)


class OraclePointRobot(PointRobot):
    """A diagnostic, not a meta-task: point-robot with the goal appended to the observation, (x, y, gx, gy).

    With the task observed, inference is not needed, so a run on it measures what the RL side (SAC,
    buffers, collection, evaluation) reaches on the same schedule: an upper bound for the meta-task.
    """

    name = "point-robot-oracle"
    obs_size = 4

    def reset(self, key, task):
        state = super().reset(key, task)
        return state.replace(obs=jnp.concatenate([state.obs, task.goal]))

    def step(self, state, action, task):
        state = super().step(state, action, task)
        return state.replace(obs=jnp.concatenate([state.obs, task.goal]))
