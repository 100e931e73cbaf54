"""Meta-World's Reach and Reach-Wall (ML1) on MJX: reach, reach-sparse, reach-wall, reach-wall-sparse.

The Sawyer arm of Meta-World 3.1.1 (`SawyerReachEnvV3`, `SawyerReachWallEnvV3`), built from its MJCF assets,
vendored under envs/assets/metaworld with the package's MIT licence. Timestep 0.0025 x 5 frames: dt = 0.0125.

- **Control.** The action a in [-1, 1]^4 moves the mocap body, which a weld drags the hand after:
  mocap_pos <- clip(mocap_pos + a[:3] / 100, hand_low, hand_high), mocap_quat <- (1, 0, 1, 0); the fingers'
  position actuators get ctrl = (a[3], -a[3]).
- **Reset** is the same for every task but for the object: from mj_resetData, 50 times mocap <- hand_init
  (0, 0.6, 0.2) and 5 physics steps at ctrl (-1, 1); then the object is put at the task's position with zero
  velocity. The first part is computed once, natively in float64 (`settled_state`), as Meta-World computes it
  at every reset.
- **Tasks** are ML1's `rand_vec`: (object position, goal) ~ U(obj_low, obj_high) x U(goal_low, goal_high),
  drawn again while the object and the goal are closer than 0.15 in the plane. The training and the test bank
  are drawn with two keys, as ML1 draws its training and test goals with two seeds.
- **Observation** (39): hand xyz, the fingers' opening ||rightclaw - leftclaw|| / 0.1 clipped to [0, 1], the
  object's xyz and quaternion (scipy's x, y, z, w from its frame), 7 zeros, the previous step's 18 values
  (at reset, the first 18 again), and the goal's 3 slots zeroed (ML1's partial observability), clipped to the
  observation space's bounds.
- **Reward** (Meta-World's v2): 10 * tolerance(d, (0, 0.05), margin ||hand_init - goal||, long tail), d the
  distance from the fingers' centre (the mean of the two end-effector sites) to the goal; success = d <= 0.05,
  in `EnvState.info["success"]`. The `-sparse` envs pay it only on success (MetaCURE's `metaworld_sparse`).
- H = 150 (MetaCURE's `max_path_length`); never terminates.

Where MJX cannot do what the MJCF asks (envs/README.md, "MetaWorld"), `sawyer_model` changes the least it can.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs.base import EnvState
from envs.mjx_base import XML_SOLVER, MjxEnv, SolverOptions, _like, mjx_forward, mjx_kinematics

ASSETS = os.path.join(os.path.dirname(__file__), "assets", "metaworld")

# The mocap orientation Meta-World sets at every step and reset (the gripper pointing down).
MOCAP_QUAT = (1.0, 0.0, 1.0, 0.0)
HAND_INIT = (0.0, 0.6, 0.2)
# SawyerXYZEnv._HAND_SPACE: the bounds of the hand's slots in the observation.
HAND_SPACE = ((-0.525, 0.348, -0.0525), (0.525, 1.025, 0.7))
TARGET_RADIUS = 0.05
# obs_obj_max_len: the object slots (position and quaternion of up to two objects).
OBJ_SLOTS = 14
# MJX's collision has no cylinder-box nor cylinder-mesh pair: the object is a prism of this many sides.
PRISM_SIDES = 16
# MJX computes mesh collisions on the convex hull: eGripperBase's has 883 vertices, which cost ~20 ms per physics
# step on the CPU; MuJoCo's own `maxhullvert` limits it to this many.
GRIPPER_HULL_VERTICES = 32
# MJX keeps this many contacts per condim (the deepest ones); exact while no more are active.
MAX_CONTACT_POINTS = 16
# The geoms of the fingers, whose contacts with the object lose their 0.001 margin (MJX has no mesh margins).
FINGER_GEOMS = ("rightclaw_it", "rightpad_geom", "leftclaw_it", "leftpad_geom")


@struct.dataclass
class ReachTask:
    goal: jax.Array  # [3] (a bank: [task, 3])
    obj_init: jax.Array  # [3] the object's position at reset


def mixed_pair_params(m: mujoco.MjModel, g1: int, g2: int) -> dict:
    """The contact parameters MuJoCo mixes for two geoms (engine_collision_driver's rule, no priorities):
    condim and friction the maxima, solref and solimp mixed by solmix (solref the minimum if either is direct)."""
    s1, s2 = m.geom_solmix[g1], m.geom_solmix[g2]
    eps = mujoco.mjMINVAL
    mix = 0.5 if s1 < eps and s2 < eps else 0.0 if s1 < eps else 1.0 if s2 < eps else s1 / (s1 + s2)
    r1, r2 = m.geom_solref[g1], m.geom_solref[g2]
    solref = mix * r1 + (1 - mix) * r2 if r1[0] > 0 and r2[0] > 0 else np.minimum(r1, r2)
    f = np.maximum(m.geom_friction[g1], m.geom_friction[g2])
    return dict(condim=int(max(m.geom_condim[g1], m.geom_condim[g2])), friction=[f[0], f[0], f[1], f[2], f[2]],
                solref=list(solref), solimp=list(mix * m.geom_solimp[g1] + (1 - mix) * m.geom_solimp[g2]))


def sawyer_model(xml: str, solver: SolverOptions = XML_SOLVER) -> mujoco.MjModel:
    """The task's MJCF as MJX can step it, with Meta-World's weld and `solver` applied.

    Changes (each also in envs/README.md): the object's cylinder becomes an inscribed prism of PRISM_SIDES sides
    of the same radius and height; its contacts with the four finger geoms become explicit pairs with MuJoCo's
    mixed parameters and no margin (the dynamic pairs' margin was 0.001); eGripperBase's convex hull keeps at
    most GRIPPER_HULL_VERTICES vertices; MJX keeps at most MAX_CONTACT_POINTS contacts per condim.
    """
    spec = mujoco.MjSpec.from_file(os.path.join(ASSETS, "sawyer_xyz", xml))
    plain = spec.compile()
    obj = spec.geom("objGeom")
    r, h = obj.size[0], obj.size[1]
    a = 2 * np.pi * (np.arange(PRISM_SIDES) + 0.5) / PRISM_SIDES
    ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    verts = np.concatenate([np.c_[ring, np.full(PRISM_SIDES, -h)], np.c_[ring, np.full(PRISM_SIDES, h)]])
    spec.add_mesh(name="objPrism", uservert=verts.ravel().tolist())
    obj.type, obj.meshname = mujoco.mjtGeom.mjGEOM_MESH, "objPrism"
    g_obj = mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
    for name in FINGER_GEOMS:
        params = mixed_pair_params(plain, g_obj, mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_GEOM, name))
        pair = spec.add_pair(geomname1="objGeom", geomname2=name)
        pair.condim, pair.friction, pair.solref, pair.solimp = (params[k] for k in ("condim", "friction", "solref",
                                                                                    "solimp"))
        pair.margin, pair.gap = 0.0, 0.0
    spec.mesh("eGripperBase").maxhullvert = GRIPPER_HULL_VERTICES
    spec.add_numeric(name="max_contact_points", data=[MAX_CONTACT_POINTS])
    m = spec.compile()
    # SawyerMocapBase.reset_mocap_welds: relative pose (0, 0, 0; -1, 0, 0, 0), torque scale 5. eq_data[11] = 0
    # keeps mj_setConst from recomputing that pose (MuJoCo 3.17's marker).
    for i in range(m.neq):
        if int(m.eq_type[i]) == int(mujoco.mjtEq.mjEQ_WELD):
            m.eq_data[i, :11] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0]
            m.eq_data[i, 11:] = 0.0
    solver.apply(m)
    return m


def settled_state(m: mujoco.MjModel, frames: int, steps: int = 50) -> mujoco.MjData:
    """SawyerXYZEnv._reset_hand from mj_resetData: `steps` times mocap <- HAND_INIT, ctrl (-1, 1), `frames`
    native physics steps (float64). The task's object placement follows it (`SawyerReach.reset`)."""
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    for _ in range(steps):
        d.mocap_pos[0], d.mocap_quat[0] = HAND_INIT, MOCAP_QUAT
        d.ctrl[:] = (-1.0, 1.0)
        mujoco.mj_step(m, d, nstep=frames)
    return d


def native_episode(m: mujoco.MjModel, rand_vec, actions, frames: int = 5, start_noise=None) -> dict:
    """Meta-World's reset and steps on the host model `m`, with native MuJoCo (float64), written out with numpy
    apart from the JAX env: the reference of the parity tests and of `experiments.physics` (solver options).

    rand_vec: (object position, goal); actions [T, 4]. `start_noise` (dq [nq], dv [nv]), if given, is added to
    the state after the reset (the yardstick of `experiments.physics`). Returns obs [T + 1, 39], and per step
    [T]: reward, success, the fingers' distance to the goal, the most active contacts of one condim, and
    `unstable`, how many times MuJoCo flagged a bad state.
    """
    from scipy.spatial.transform import Rotation

    hand_low, hand_high = np.asarray(SawyerReach.hand_low), np.asarray(SawyerReach.hand_high)
    obs_lo, obs_hi = np.r_[HAND_SPACE[0], -1.0], np.r_[HAND_SPACE[1], 1.0]
    d = mujoco.MjData(m)
    idx = lambda kind, name: mujoco.mj_name2id(m, kind, name)  # noqa: E731
    hand, rc, lc, obj = (idx(mujoco.mjtObj.mjOBJ_BODY, n) for n in ("hand", "rightclaw", "leftclaw", "obj"))
    sites = [idx(mujoco.mjtObj.mjOBJ_SITE, n) for n in ("rightEndEffector", "leftEndEffector")]
    mujoco.mj_resetData(m, d)
    for _ in range(50):
        d.mocap_pos[0], d.mocap_quat[0], d.ctrl[:] = HAND_INIT, MOCAP_QUAT, (-1, 1)
        mujoco.mj_step(m, d, nstep=frames)
    d.qpos[9:12], d.qvel[9:15] = rand_vec[:3], 0.0
    if start_noise is not None:
        d.qpos[:] += start_noise[0]
        d.qvel[:] += start_noise[1]
    mujoco.mj_forward(m, d)
    goal = np.asarray(rand_vec[3:], np.float64)

    def frame():
        grip = np.clip(np.linalg.norm(d.xpos[rc] - d.xpos[lc]) / 0.1, 0, 1)
        quat = Rotation.from_matrix(d.xmat[obj].reshape(3, 3)).as_quat()
        c = np.concatenate([d.xpos[hand], [grip], d.xpos[obj], quat, np.zeros(7)])
        c[:4] = np.clip(c[:4], obs_lo, obs_hi)
        return c

    c = frame()
    obs, reward, success, dist, contacts = [np.concatenate([c, c, np.zeros(3)])], [], [], [], []
    margin = np.linalg.norm(np.asarray(HAND_INIT) - goal)
    bad = [int(getattr(mujoco.mjtWarning, w)) for w in ("mjWARN_BADQACC", "mjWARN_BADQVEL", "mjWARN_BADQPOS")]
    for a in np.clip(np.asarray(actions, np.float64), -1, 1):
        d.mocap_pos[0] = np.clip(d.mocap_pos[0] + a[:3] / 100, hand_low, hand_high)
        d.mocap_quat[0], d.ctrl[:] = MOCAP_QUAT, (a[3], -a[3])
        mujoco.mj_step(m, d, nstep=frames)
        mujoco.mj_forward(m, d)
        obs.append(np.concatenate([frame(), obs[-1][:18], np.zeros(3)]))
        r = np.linalg.norm(d.site_xpos[sites].mean(0) - goal)
        x = (r - TARGET_RADIUS) / margin  # long-tail tolerance: 1 / ((3x)^2 + 1), 0.1 at the margin
        reward.append(10.0 if r <= TARGET_RADIUS else 10.0 / (9 * x * x + 1))
        success.append(r <= TARGET_RADIUS)
        dist.append(r)
        dims = [int(c.dim) for c in d.contact[: d.ncon]]
        contacts.append(max([dims.count(k) for k in set(dims)], default=0))
    return dict(obs=np.array(obs), reward=np.array(reward), success=np.array(success), dist=np.array(dist),
                contacts=np.array(contacts), unstable=sum(int(d.warning[i].number) for i in bad))


def quat_from_matrix(mat: jax.Array) -> jax.Array:
    """scipy's Rotation.from_matrix(mat).as_quat() (x, y, z, w; Markley's method, not made canonical): the branch
    of the largest of the diagonal and the trace, then normalised. mat: [3, 3], orthogonal."""
    trace = mat[0, 0] + mat[1, 1] + mat[2, 2]
    choice = jnp.argmax(jnp.stack([mat[0, 0], mat[1, 1], mat[2, 2], trace]))

    def diag(i):
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [None] * 4
        q[i] = 1 - trace + 2 * mat[i, i]
        q[j] = mat[j, i] + mat[i, j]
        q[k] = mat[k, i] + mat[i, k]
        q[3] = mat[k, j] - mat[j, k]
        return jnp.stack(q)

    quats = jnp.stack([diag(0), diag(1), diag(2), jnp.stack([
        mat[2, 1] - mat[1, 2], mat[0, 2] - mat[2, 0], mat[1, 0] - mat[0, 1], 1 + trace])])
    q = quats[choice]
    return q / jnp.linalg.norm(q)


def tolerance_long_tail(x: jax.Array, upper: float, margin: jax.Array, value_at_margin: float = 0.1) -> jax.Array:
    """dm_control's tolerance(x, bounds=(0, upper), margin, sigmoid='long_tail') for x >= 0 and margin > 0."""
    scale = np.sqrt(1.0 / value_at_margin - 1.0)
    d = (x - upper) / margin
    return jnp.where(x <= upper, 1.0, 1.0 / ((d * scale) ** 2 + 1.0))


class SawyerReach(MjxEnv):
    """ML1 reach (Meta-World's `reach-v3`): move the fingers' centre to an unobserved goal."""

    name = "reach"
    xml = "sawyer_reach_v3.xml"
    n_frames = 5
    qpos_noise = 0.0
    qvel_noise = 0.0
    torso = "hand"
    obs_size = 39
    action_size = 4
    episode_length = 150
    can_terminate = False
    has_success = True
    # the CPU's new fusion emitters recompute the body tree's chain in every fused consumer: 0.4 s for one
    # kinematics pass of this 14-deep arm (0.1 ms without them)
    cpu_compiler_options = (("xla_cpu_use_fusion_emitters", False),)
    sparse = False
    goal_low, goal_high = (-0.1, 0.8, 0.05), (0.1, 0.9, 0.3)
    obj_low, obj_high = (-0.1, 0.6, 0.02), (0.1, 0.7, 0.02)
    hand_low, hand_high = (-0.5, 0.40, 0.05), (0.5, 1.0, 0.5)
    action_scale = 0.01
    # ML1's resampling rule: the object and the goal at least this far apart in the plane
    min_goal_obj_distance = 0.15

    # The MJCF asks for Newton with 50 iterations and 50 line-search iterations at tolerance 1e-10, which MJX
    # pays for: 45 ms a control step at batch 64 on an H200, 18 ms at 10 and 10. 8 and 8 is the
    # cheapest set whose episodes stay inside the reference's own spread on both tasks (`python -m
    # experiments.physics --robots sawyer-reach,sawyer-reach-wall`; envs/README.md, "Solver options").
    default_solver = SolverOptions(iterations=8, ls_iterations=8)

    @classmethod
    def load_model(cls, solver):
        return sawyer_model(cls.xml, solver)

    @property
    def ctrl_size(self):
        return 2

    def __init__(self, solver: SolverOptions | None = None):
        super().__init__(solver)
        m = self.mj_model
        ids = lambda kind, *names: [mujoco.mj_name2id(m, kind, n) for n in names]  # noqa: E731
        self.hand_id, self.rightclaw_id, self.leftclaw_id, self.obj_id = ids(
            mujoco.mjtObj.mjOBJ_BODY, "hand", "rightclaw", "leftclaw", "obj")
        self.finger_sites = np.asarray(ids(mujoco.mjtObj.mjOBJ_SITE, "rightEndEffector", "leftEndEffector"))
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "objjoint")
        self.obj_qpos = int(m.jnt_qposadr[joint])
        self.obj_dof = int(m.jnt_dofadr[joint])
        settled = settled_state(m, self.n_frames)
        self.settled = {k: np.array(getattr(settled, k)) for k in (
            "qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart")}
        lo = np.concatenate([HAND_SPACE[0], [-1.0], np.full(OBJ_SLOTS, -np.inf)])
        hi = np.concatenate([HAND_SPACE[1], [1.0], np.full(OBJ_SLOTS, np.inf)])
        self._obs_lo, self._obs_hi = jnp.asarray(lo), jnp.asarray(hi)

    # ---- tasks -------------------------------------------------------------
    def sample_tasks(self, key, n):
        """ML1's goals: U(obj_low, obj_high) x U(goal_low, goal_high), the rejected ones drawn again."""
        lo = np.concatenate([self.obj_low, self.goal_low])
        hi = np.concatenate([self.obj_high, self.goal_high])
        out = np.zeros((n, 6), np.asarray(jax.random.uniform(key, ())).dtype)
        todo = np.arange(n)
        while todo.size:
            key, k = jax.random.split(key)
            rv = np.asarray(jax.random.uniform(k, (todo.size, 6), minval=lo, maxval=hi))
            ok = np.linalg.norm(rv[:, :2] - rv[:, 3:5], axis=1) >= self.min_goal_obj_distance
            out[todo[ok]] = rv[ok]
            todo = todo[~ok]
        return ReachTask(goal=jnp.asarray(out[:, 3:]), obj_init=jnp.asarray(out[:, :3]))

    # ---- simulator readings --------------------------------------------------
    def current_obs(self, data: mjx.Data) -> jax.Array:
        """The 18 values of the current frame, clipped (data: positions of the current qpos)."""
        gripper = jnp.linalg.norm(data.xpos[self.rightclaw_id] - data.xpos[self.leftclaw_id]) / 0.1
        # objGeom's frame is the object's body frame in the MJCF (the prism's mesh frame may turn about z)
        quat = quat_from_matrix(data.xmat[self.obj_id])
        curr = jnp.concatenate([data.xpos[self.hand_id], jnp.clip(gripper, 0.0, 1.0)[None], data.xpos[self.obj_id],
                                quat, jnp.zeros(OBJ_SLOTS - 7, quat.dtype)])
        return jnp.clip(curr, self._obs_lo.astype(curr.dtype), self._obs_hi.astype(curr.dtype))

    def tcp_center(self, data: mjx.Data) -> jax.Array:
        return jnp.mean(data.site_xpos[self.finger_sites], axis=0)

    def reward_and_success(self, data: mjx.Data, task: ReachTask):
        """(dense reward, success) at the state `data` (positions of the current qpos)."""
        d = jnp.linalg.norm(self.tcp_center(data) - task.goal)
        margin = jnp.linalg.norm(jnp.asarray(HAND_INIT, d.dtype) - task.goal)
        success = d <= TARGET_RADIUS
        return 10.0 * tolerance_long_tail(d, TARGET_RADIUS, margin), success

    def reward(self, dense: jax.Array, success: jax.Array) -> jax.Array:
        return jnp.where(success, dense, 0.0) if self.sparse else dense

    # ---- MetaEnv -----------------------------------------------------------
    def ctrl(self, action):
        a = jnp.clip(action, -1.0, 1.0)
        return jnp.stack([a[3], -a[3]])

    def reset_state(self, task: ReachTask) -> mjx.Data:
        """The physics at reset: the settled arm, the object at the task's position at rest."""
        dtype = self._data0.qpos.dtype
        s = {k: jnp.asarray(v, dtype) for k, v in self.settled.items()}
        q, v = self.obj_qpos, self.obj_dof
        qpos = s["qpos"].at[q: q + 3].set(task.obj_init.astype(dtype))
        qvel = s["qvel"].at[v: v + 6].set(0.0)
        return self._data0.replace(qpos=qpos, qvel=qvel, ctrl=s["ctrl"], mocap_pos=s["mocap_pos"],
                                   mocap_quat=s["mocap_quat"], qacc_warmstart=s["qacc_warmstart"])

    def reset(self, key, task):
        del key  # Meta-World's reset is deterministic given the task
        model = self.task_model(task)
        data = mjx_forward(model, self.reset_state(task))
        curr = self.current_obs(data)
        zero = jnp.zeros((), data.qpos.dtype)
        return EnvState(obs=jnp.concatenate([curr, curr, jnp.zeros(3, curr.dtype)]), reward=zero,
                        terminated=jnp.zeros((), bool), physics=data, info={"success": jnp.zeros((), bool)})

    def step(self, state, action, task):
        model = self.task_model(task)
        a = jnp.clip(action, -1.0, 1.0)
        data0 = state.physics
        lo, hi = (jnp.asarray(b, data0.mocap_pos.dtype) for b in (self.hand_low, self.hand_high))
        mocap = jnp.clip(data0.mocap_pos + self.action_scale * a[:3].astype(lo.dtype), lo, hi)
        data0 = data0.replace(mocap_pos=mocap, mocap_quat=jnp.broadcast_to(
            jnp.asarray(MOCAP_QUAT, lo.dtype), data0.mocap_quat.shape))
        data = self.physics_step(model, data0, self.ctrl(a).astype(lo.dtype))
        # mj_step leaves the positions of the step's start; Meta-World reads them after an mj_forward
        now = mjx_kinematics(model, data)
        curr = self.current_obs(now)
        dense, success = self.reward_and_success(now, task)
        new = EnvState(
            obs=jnp.concatenate([curr, state.obs[:18], jnp.zeros(3, curr.dtype)]),
            reward=jnp.asarray(self.reward(dense, success), state.reward.dtype),
            terminated=jnp.zeros((), bool),
            physics=data,
            info={"success": success},
        )
        return _like(new, state)

    def task_position(self, state):
        return state.obs[:2]


class SawyerReachSparse(SawyerReach):
    """reach with MetaCURE's sparse reward: r if success else 0 (SPEC_METACURE section 6.2)."""

    name = "reach-sparse"
    sparse = True


class SawyerReachWall(SawyerReach):
    """ML1 reach-wall (`reach-wall-v3`): a wall between the start and the goals."""

    name = "reach-wall"
    xml = "sawyer_reach_wall_v3.xml"
    goal_low, goal_high = (-0.05, 0.85, 0.05), (0.05, 0.9, 0.3)
    obj_low, obj_high = (-0.05, 0.6, 0.015), (0.05, 0.65, 0.015)


class SawyerReachWallSparse(SawyerReachWall):
    """reach-wall with MetaCURE's sparse reward."""

    name = "reach-wall-sparse"
    sparse = True
