"""hopper-rand-params and walker-rand-params on MJX (SPEC section 5).

A task rescales every element of four model fields: body mass and body
inertia by 1.5^U(-3, 3), dof damping by 1.3^U(-3, 3), geom friction by
1.5^U(-3, 3) (rand_param_envs' ranges). Each task's model is built once on the
host: the fields are scaled on a copy of the `mujoco.MjModel`,
`mujoco.mj_setConst` recomputes the derived constants, and `mjx.put_model`
converts it. The bank keeps, per task, the scaled fields and every derived
field that mj_setConst changes (`DERIVED_FIELDS`), stacked on the task axis;
`step` swaps them into the shared `mjx.Model`, so vmapping over tasks vmaps
over models.

brax's MJCFs moved rootx/rootz to the torso's height (1.25) and dropped the
joint refs, so qpos[1] is the height change. The torso height z used below is
qpos[1] + 1.25, which is gym's qpos[1]. dt: 8 frames of 0.002 = 0.016, the
authors' 0.004 x 4. Reset noise U(+-0.005) on qpos and qvel.

Observation: qpos[1:] with the height z in place of qpos[1], then
clip(qvel, -10, 10): 11 for the hopper, 17 for the walker.
Reward: (x' - x) / dt + 1 - 1e-3 ||a||^2, with x = qpos[0].
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs.mjx_base import PlanarMjxEnv, SolverOptions

# field -> base of the log-uniform scale, base ** U(-3, 3) per element
SCALED_FIELDS = {"body_mass": 1.5, "body_inertia": 1.5, "dof_damping": 1.3, "geom_friction": 1.5}
LOG_SCALE_LIMIT = 3.0
# what mj_setConst recomputes when the fields above change (the tests check this list is complete)
DERIVED_FIELDS = (
    "body_subtreemass",
    "body_invweight0",
    "dof_invweight0",
    "dof_M0",
    "actuator_acc0",
    "cam_poscom0",
    "light_poscom0",
)
MODEL_FIELDS = tuple(SCALED_FIELDS) + DERIVED_FIELDS


@struct.dataclass
class RandParamsTask:
    """scale: field -> [*field shape] multipliers; model: field -> that task's mjx.Model field.

    A bank puts a leading task axis on every leaf.
    """

    scale: dict
    model: dict


class RandParams(PlanarMjxEnv):
    n_frames = 8
    qpos_noise = 0.005
    qvel_noise = 0.005
    episode_length = 200
    use_next_obs_in_context = True
    ctrl_cost = 1e-3
    healthy_reward = 1.0
    max_obs_qvel = 10.0

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.torso_height0 = float(self.mj_model.body_pos[self.torso_id, 2])

    # ---- tasks ---------------------------------------------------------------
    def build_mj_model(self, scale: dict) -> mujoco.MjModel:
        """A host copy of the model with `scale` applied and mj_setConst run."""
        m = copy.copy(self.mj_model)
        for field in SCALED_FIELDS:
            getattr(m, field)[:] = getattr(self.mj_model, field) * np.asarray(scale[field], np.float64)
        mujoco.mj_setConst(m, mujoco.MjData(m))
        return m

    ood_range = "log-scale exponents of magnitude U(3, 4), either sign, per element (training: U(-3, 3))"

    def sample_tasks(self, key, n):
        keys = jax.random.split(key, len(SCALED_FIELDS))
        scale = {
            field: np.asarray(
                base
                ** jax.random.uniform(
                    k,
                    (n,) + getattr(self.mj_model, field).shape,
                    minval=-LOG_SCALE_LIMIT,
                    maxval=LOG_SCALE_LIMIT,
                )
            )
            for k, (field, base) in zip(keys, SCALED_FIELDS.items())
        }
        return self.tasks_from_scales(scale)

    def sample_ood_tasks(self, key, n):
        scale = {}
        for k, (field, base) in zip(jax.random.split(key, len(SCALED_FIELDS)), SCALED_FIELDS.items()):
            k_mag, k_sign = jax.random.split(k)
            shape = (n,) + getattr(self.mj_model, field).shape
            magnitude = jax.random.uniform(k_mag, shape, minval=LOG_SCALE_LIMIT, maxval=LOG_SCALE_LIMIT + 1.0)
            sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, shape), 1.0, -1.0)
            scale[field] = np.asarray(base ** (sign * magnitude))
        return self.tasks_from_scales(scale)

    def tasks_from_scales(self, scale: dict) -> RandParamsTask:
        """A bank from per-task multipliers, field -> [task, *field shape]; runs on the host."""
        scale = {f: np.asarray(s) for f, s in scale.items()}
        n = len(scale["body_mass"])
        models = []
        for i in range(n):
            mx = mjx.put_model(self.build_mj_model({f: s[i] for f, s in scale.items()}), impl="jax")
            models.append({f: np.asarray(getattr(mx, f)) for f in MODEL_FIELDS})
        model = {f: np.stack([m[f] for m in models]) for f in MODEL_FIELDS}
        return RandParamsTask(scale=scale, model=model)

    def task_model(self, task):
        return self.mjx_model.replace(**task.model)

    def task_mj_model(self, task):
        return self.build_mj_model(jax.tree.map(np.asarray, task.scale))

    # ---- dynamics ------------------------------------------------------------
    def height(self, data):
        return data.qpos[1] + self.torso_height0

    def _obs(self, data, task):
        pos = data.qpos[1:].at[0].set(self.height(data))
        return jnp.concatenate([pos, jnp.clip(data.qvel, -self.max_obs_qvel, self.max_obs_qvel)])

    def _reward_and_done(self, data0, data, action, task):
        forward = (data.qpos[0] - data0.qpos[0]) / self.dt
        reward = forward + self.healthy_reward - self.ctrl_cost * jnp.sum(action**2)
        return reward, ~self.healthy(data)

    def healthy(self, data):
        raise NotImplementedError


class HopperRandParams(RandParams):
    """Healthy while finite, |(qpos, qvel)[2:]| < 100, z > 0.7 and |angle| < 0.2."""

    name = "hopper-rand-params"
    xml = "hopper.xml"
    obs_size = 11
    action_size = 3
    # 1 of the MJCF's 4 iterations stays inside the reference's spread (envs/README.md, "Solver options");
    # 8 line-search steps gave the same episodes as MuJoCo's 50, 4 parted MJX from native MuJoCo
    default_solver = SolverOptions(iterations=1, ls_iterations=8)

    def healthy(self, data):
        state = jnp.concatenate([data.qpos, data.qvel])
        return (
            jnp.all(jnp.isfinite(state))
            & jnp.all(jnp.abs(state[2:]) < 100.0)
            & (self.height(data) > 0.7)
            & (jnp.abs(data.qpos[2]) < 0.2)
        )


class WalkerRandParams(RandParams):
    """Healthy while 0.8 < z < 2.0 and |angle| < 1.0."""

    name = "walker-rand-params"
    xml = "walker2d.xml"
    obs_size = 17
    action_size = 6
    # the MJCF's 4 iterations: with 1 some episodes blow up, and with 2 MJX's episodes run on to H steps
    # leave the reference's spread (envs/README.md, "Solver options"); 8 line-search steps gave the same
    # episodes as MuJoCo's 50, 4 parted MJX from native MuJoCo
    default_solver = SolverOptions(iterations=4, ls_iterations=8)

    def healthy(self, data):
        z = self.height(data)
        return (z > 0.8) & (z < 2.0) & (jnp.abs(data.qpos[2]) < 1.0)
