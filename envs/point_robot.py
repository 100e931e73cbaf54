"""Point-robot meta-tasks in pure JAX (SPEC section 5).

The robot starts at the origin; each step moves it by 0.1 * clip(a, -1, 1) and
clips the position to [-5, 5]. The reward is computed after the move.

`point-robot` observes (x, y, d), d = ||p - g|| after the move (at reset, the
distance from the start), as the authors' envs/pointRobot.py does. With d in the
state, the local context c_{t-1} = (s_{t-1}, a_{t-1}, r_{t-1}) holds two distance
readings, d_{t-1} and d_t = -r_{t-1}: the finite difference along a_{t-1} that
the paper credits for the local embedding (§V-A, Fig. 4). `point-robot-xy` is the
same task observing (x, y) only, kept for comparison; `sparse-point-robot`
observes (x, y) too.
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
    """Dense reward -||p - g||, goal at angle U[0, 2pi) on the unit circle, H = 20; obs (x, y, d)."""

    name = "point-robot"
    obs_size = 3
    action_size = 2
    episode_length = 20
    can_terminate = False
    max_angle = 2.0 * jnp.pi

    ood_range = "goals at radius 1.5, angle U[0, 2pi)"

    def sample_tasks(self, key, n):
        angle = jax.random.uniform(key, (n,), minval=0.0, maxval=self.max_angle)
        return GoalTask(goal=jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1))

    def sample_ood_tasks(self, key, n):
        angle = jax.random.uniform(key, (n,), minval=0.0, maxval=2.0 * jnp.pi)
        return GoalTask(goal=1.5 * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1))

    def observe(self, pos, goal):
        """The observation at position pos [..., 2] of the task with goal [2]."""
        return jnp.concatenate([pos, jnp.linalg.norm(pos - goal, axis=-1, keepdims=True)], axis=-1)

    def reset(self, key, task):
        del key  # the robot always starts at the origin
        pos = jnp.zeros(2)
        return EnvState(obs=self.observe(pos, task.goal), reward=jnp.zeros(()), terminated=jnp.zeros((), bool),
                        physics=pos)

    def reward(self, pos, goal):
        return -jnp.linalg.norm(pos - goal, axis=-1)

    def step(self, state, action, task):
        pos = jnp.clip(state.physics + 0.1 * jnp.clip(action, -1.0, 1.0), -5.0, 5.0)
        return EnvState(
            obs=self.observe(pos, task.goal),
            reward=self.reward(pos, task.goal),
            terminated=jnp.zeros((), bool),
            physics=pos,
        )


class PointRobotXY(PointRobot):
    """point-robot observing the position alone, (x, y): no input of the policy holds two distance readings."""

    name = "point-robot-xy"
    obs_size = 2

    def observe(self, pos, goal):
        return pos


class SparsePointRobot(PointRobotXY):
    """Goal angle U[0, pi); reward 1 - ||p - g|| inside radius 0.2, else 0 (oyster's radius); obs (x, y)."""

    name = "sparse-point-robot"
    max_angle = jnp.pi
    ood_range = "goal angles U[pi, 2pi) on the unit circle (the lower half)"

    def sample_ood_tasks(self, key, n):
        angle = jax.random.uniform(key, (n,), minval=jnp.pi, maxval=2.0 * jnp.pi)
        return GoalTask(goal=jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1))
    goal_radius = 0.2

    def reward(self, pos, goal):
        dist = jnp.linalg.norm(pos - goal, axis=-1)
        return jnp.where(dist <= self.goal_radius, 1.0 - dist, 0.0)


class OraclePointRobot(PointRobot):
    """A diagnostic, not a meta-task: point-robot with the goal appended to the observation, (x, y, d, gx, gy).

    With the task observed, inference is not needed, so a run on it measures what the RL side (SAC,
    buffers, collection, evaluation) reaches on the same schedule: an upper bound for the meta-task.
    """

    name = "point-robot-oracle"
    obs_size = 5

    def observe(self, pos, goal):
        return jnp.concatenate([super().observe(pos, goal), jnp.broadcast_to(goal, pos.shape)], axis=-1)
