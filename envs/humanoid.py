"""humanoid-dir on MJX (SPEC section 5, oyster's humanoid_dir).

brax's humanoid.xml, timestep 0.003 x 5 frames (dt = 0.015); reset noise
U(+-0.01) on qpos and qvel. Observation (376): qpos[2:] (22), qvel (23),
cinert (14 x 10), cvel (14 x 6), qfrc_actuator (23), cfrc_ext (14 x 6), the
world body included, as gym's humanoid.

cfrc_ext needs MuJoCo's RNE post-constraint pass, which mj_step does not run;
MJX offers it as `mjx.rne_postconstraint`, called after the last frame (and
after reset's forward); only its cfrc_ext is kept (cacc and cfrc_int stay
unset). The authors' MuJoCo 1.5 computed it inside every forward pass, so it
is kept, cost term included.

Reward: 0.25 * <(cos t, sin t), com_xy' - com_xy> / opt.timestep (oyster's
divisor: the physics timestep, not dt) + 5 - 0.1 ||ctrl||^2
- min(5e-7 ||cfrc_ext||^2, 10), com = mass-weighted xipos. ctrl is the
rescaled action in the actuators' range [-0.4, 0.4]. Terminated when qpos[2]
leaves [1, 2].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.mjx_base import MjxEnv, SolverOptions, data_field, mjx_rne_postconstraint, replace_data_field


@struct.dataclass
class AngleTask:
    angle: jax.Array  # [] goal direction in radians (a bank: [task])


class HumanoidDir(MjxEnv):
    name = "humanoid-dir"
    xml = "humanoid.xml"
    n_frames = 5
    qpos_noise = 0.01
    qvel_noise = 0.01
    obs_size = 376
    action_size = 17
    episode_length = 200
    healthy_z = (1.0, 2.0)
    forward_weight = 0.25
    alive_bonus = 5.0
    ctrl_cost = 0.1
    impact_cost = 5e-7
    max_impact_cost = 10.0
    # 4 of the MJCF's 8 iterations: 2 moved the return and velocity outside the reference's spread
    # (envs/README.md, "Solver options"); 8 line-search steps gave the same episodes as MuJoCo's 50,
    # 4 parted MJX from native MuJoCo (5.8e-5 in 1 of 6 starts)
    default_solver = SolverOptions(iterations=4, ls_iterations=8)

    def sample_tasks(self, key, n):
        return AngleTask(angle=jax.random.uniform(key, (n,), minval=0.0, maxval=2.0 * jnp.pi))

    def _post_step(self, model, data):
        # keep only cfrc_ext: the pass's cacc and cfrc_int (a sweep over the body tree) go unused,
        # and XLA drops their computation
        cfrc_ext = data_field(mjx_rne_postconstraint(model, data), "cfrc_ext")
        return replace_data_field(data, "cfrc_ext", cfrc_ext)

    def _obs(self, data, task):
        return jnp.concatenate(
            [
                data.qpos[2:],
                data.qvel,
                data_field(data, "cinert").ravel(),
                data.cvel.ravel(),
                data.qfrc_actuator,
                data_field(data, "cfrc_ext").ravel(),
            ]
        )

    def mass_center(self, data):
        mass = self.mjx_model.body_mass
        return jnp.sum(mass[:, None] * data.xipos, axis=0) / jnp.sum(mass)

    def _reward_and_done(self, data0, data, action, task):
        goal = jnp.stack([jnp.cos(task.angle), jnp.sin(task.angle)])
        delta = self.mass_center(data)[:2] - self.mass_center(data0)[:2]
        forward = self.forward_weight * jnp.dot(goal, delta) / self.timestep
        ctrl_cost = self.ctrl_cost * jnp.sum(data.ctrl**2)
        cfrc_ext = data_field(data, "cfrc_ext")
        impact = jnp.minimum(self.impact_cost * jnp.sum(cfrc_ext**2), self.max_impact_cost)
        reward = forward + self.alive_bonus - ctrl_cost - impact
        z = data.qpos[2]
        lo, hi = self.healthy_z
        return reward, (z < lo) | (z > hi)
