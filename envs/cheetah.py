"""Half-cheetah meta-tasks on MJX (SPEC section 5): cheetah-vel, cheetah-vel-sparse, cheetah-dir.

brax's half_cheetah.xml, timestep 0.01 x 5 frames, so dt = 0.05 as in the
authors' gym env. Observation (20): qpos[1:] (8), qvel (9), torso `xpos` (3,
gym's get_body_com, absolute x included). v_x = (qpos[0]' - qpos[0]) / dt.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.mjx_base import PlanarMjxEnv, SolverOptions, fixed_task_banks


@struct.dataclass
class VelocityTask:
    velocity: jax.Array  # [] target forward velocity (a bank: [task])


@struct.dataclass
class DirectionTask:
    direction: jax.Array  # [] +1 forward, -1 backward (a bank: [task])


class Cheetah(PlanarMjxEnv):
    xml = "half_cheetah.xml"
    n_frames = 5
    qpos_noise = 0.1
    qvel_noise = 0.1
    qvel_noise_normal = True
    obs_size = 20
    action_size = 6
    episode_length = 200
    ctrl_cost = 0.05
    # the MJCF's 4 iterations: 2 already moved the velocity distribution outside the reference's spread
    # (envs/README.md, "Solver options"); 4 line-search steps stayed inside it and, unlike the other
    # robots, kept MJX equal to native MuJoCo (at 2 iterations they did not)
    default_solver = SolverOptions(iterations=4, ls_iterations=4)

    def _obs(self, data, task):
        return jnp.concatenate([data.qpos[1:], data.qvel, data.xpos[self.torso_id]])

    def forward_velocity(self, data0, data):
        return (data.qpos[0] - data0.qpos[0]) / self.dt


class CheetahVel(Cheetah):
    """Target velocity v ~ U[0, 2]; reward -|v_x - v| - 0.05 ||a||^2; never terminates."""

    name = "cheetah-vel"
    max_velocity = 2.0
    ood_velocity = (2.0, 3.0)

    @property
    def ood_range(self):
        return f"target velocity U[{self.ood_velocity[0]:g}, {self.ood_velocity[1]:g}]"

    def sample_tasks(self, key, n):
        return VelocityTask(velocity=jax.random.uniform(key, (n,), minval=0.0, maxval=self.max_velocity))

    def sample_ood_tasks(self, key, n):
        lo, hi = self.ood_velocity
        return VelocityTask(velocity=jax.random.uniform(key, (n,), minval=lo, maxval=hi))

    def _reward_and_done(self, data0, data, action, task):
        err = jnp.abs(self.forward_velocity(data0, data) - task.velocity)
        return -err - self.ctrl_cost * jnp.sum(action**2), False


class CheetahVelSparse(CheetahVel):
    """MetaCURE's: v ~ U[0, 3]; reward (2 - |v_x - v| within 0.5 of v, else 0) - 0.05 ||a||^2; H = 64."""

    name = "cheetah-vel-sparse"
    max_velocity = 3.0
    ood_velocity = (3.0, 4.0)
    episode_length = 64
    goal_radius = 0.5
    # done is never set (SPEC_METACURE section 6.1): the MetaCURE family's meta-episodes, which have no early end,
    # need the env to say so. (The other cheetahs never terminate either, but keep the flag's default, so that
    # their GLOBEX and PEARL programs stay as they were.)
    can_terminate = False

    def _reward_and_done(self, data0, data, action, task):
        err = jnp.abs(self.forward_velocity(data0, data) - task.velocity)
        sparse = jnp.where(err <= self.goal_radius, 2.0 - err, 0.0)
        return sparse - self.ctrl_cost * jnp.sum(action**2), False


class CheetahDir(Cheetah):
    """Direction d in {-1, +1}; reward d * v_x - 0.05 ||a||^2. Two fixed tasks: test = train."""

    name = "cheetah-dir"
    fixed_tasks = True
    directions = (-1.0, 1.0)

    def sample_tasks(self, key, n):
        idx = jax.random.randint(key, (n,), 0, len(self.directions))
        return DirectionTask(direction=jnp.asarray(self.directions)[idx])

    def fixed_bank(self):
        return DirectionTask(direction=jnp.asarray(self.directions))

    def task_banks(self, key, num_train, num_test):
        return fixed_task_banks(self, self.fixed_bank(), num_train, num_test)

    def _reward_and_done(self, data0, data, action, task):
        v = self.forward_velocity(data0, data)
        return task.direction * v - self.ctrl_cost * jnp.sum(action**2), False

