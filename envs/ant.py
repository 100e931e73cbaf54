"""ant-dir on MJX (SPEC section 5): run forward or backward along x.

brax's ant.xml, timestep 0.01 x 5 frames (dt = 0.05). The episode starts from
the MJCF's `init_qpos` (brax's standing pose, legs inside their joint ranges)
plus qpos U(+-0.1) and qvel 0.1 N(0, 1). Observation (27, brax's ant):
qpos[2:] (13), qvel (14).

Reward: <(cos t, sin t), torso xy' - torso xy> / dt + 1 - 0.5 ||a||^2, with the
torso position `xpos` (gym's get_body_com). The contact cost is dropped, as in
brax's ant. Terminated when the torso height qpos[2] leaves [0.2, 1.0].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.mjx_base import MjxEnv, SolverOptions, fixed_task_banks


@struct.dataclass
class AngleTask:
    angle: jax.Array  # [] goal direction in radians (a bank: [task])


class AntDir(MjxEnv):
    name = "ant-dir"
    xml = "ant.xml"
    n_frames = 5
    qpos_noise = 0.1
    qvel_noise = 0.1
    qvel_noise_normal = True
    obs_size = 27
    action_size = 8
    episode_length = 200
    fixed_tasks = True
    angles = (0.0, np.pi)
    healthy_z = (0.2, 1.0)
    survive_reward = 1.0
    ctrl_cost = 0.5
    # the MJCF's 4 iterations: with 2 the ant falls in half the steps (envs/README.md, "Solver options");
    # 8 line-search steps gave the same episodes as MuJoCo's 50; 4 moved the return out of the spread
    default_solver = SolverOptions(iterations=4, ls_iterations=8)

    def _init_qpos(self, m):
        return np.asarray(m.numeric("init_qpos").data, dtype=np.float64).copy()

    def sample_tasks(self, key, n):
        idx = jax.random.randint(key, (n,), 0, len(self.angles))
        return AngleTask(angle=jnp.asarray(self.angles)[idx])

    def fixed_bank(self):
        return AngleTask(angle=jnp.asarray(self.angles))

    def task_banks(self, key, num_train, num_test):
        return fixed_task_banks(self, self.fixed_bank(), num_train, num_test)

    def _obs(self, data, task):
        return jnp.concatenate([data.qpos[2:], data.qvel])

    def _reward_and_done(self, data0, data, action, task):
        goal = jnp.stack([jnp.cos(task.angle), jnp.sin(task.angle)])
        progress = jnp.dot(data.xpos[self.torso_id, :2] - data0.xpos[self.torso_id, :2], goal) / self.dt
        reward = progress + self.survive_reward - self.ctrl_cost * jnp.sum(action**2)
        z = data.qpos[2]
        lo, hi = self.healthy_z
        return reward, (z < lo) | (z > hi)
