"""Shared MJX machinery for the MuJoCo meta-tasks (SPEC section 5).

Every robot loads its MJCF from brax's assets, applies one set of solver
options (`SolverOptions`), and steps with MJX's JAX implementation. The
physics state carried in `EnvState.physics` is the full `mjx.Data`, so the
solver's warm start survives between control steps exactly as in native
MuJoCo, which the parity tests rely on.

Subclasses set the MJCF, the frame count and the reset noise, and fill in
`_obs` and `_reward_and_done`; `_post_step` adds quantities mjx.step leaves
out, and `task_model` / `task_mj_model` serve tasks that change the physics.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import threading

import brax
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.base import EnvState, MetaEnv

# The lock a trace of MJX's constraint solver holds (see "the Newton loop with a fixed trip count" below).
_SWAP = threading.RLock()


def _solver_traced(fn):
    """fn (an MJX entry point that runs the constraint solver), traced while holding the solver's lock: while one
    thread traces a fixed-loop function (solver_while_loop), a trace of fn in another thread waits, so it never
    takes that loop's form. Only the trace holds it; the compiled function runs without it."""

    @functools.wraps(fn)
    def traced(*args):
        with _SWAP:
            return fn(*args)

    return traced


# mjx.step and mjx.forward as jitted functions. Inside the trainer's programs each call is then a nested jit:
# JAX traces it once per argument signature and caches its batching, where a plain call is traced again, and
# batched again each time a scan's batching rule re-batches the episode body (until the carry's batching
# settles). XLA inlines the nested calls, so the compiled program computes the same; lowering the cheetah-vel
# epoch takes about 40% less time (BENCHMARKS.md section 5.2).
mjx_step = jax.jit(_solver_traced(mjx.step))
mjx_forward = jax.jit(_solver_traced(mjx.forward))
mjx_kinematics = jax.jit(mjx.kinematics)
mjx_rne_postconstraint = jax.jit(mjx.rne_postconstraint)


# ---- the Newton loop with a fixed trip count (`SolverOptions.newton_loop="fixed"`) -------------------------
# MJX's constraint solver iterates in a `jax.lax.while_loop` until the solution converges or `iterations` is
# reached. Its trip count is data-dependent, so XLA's GPU runtime evaluates the condition, copies it to the host
# and waits for the stream to drain before every trip (and once more at the end): about `iterations` + 1 host
# round trips per physics step. Vmapped, the loop already runs until every episode of the batch is done, each
# trip computing every episode and keeping the finished ones' state (a select), and a batch of 70 or more
# episodes reaches the cap on most steps (BENCHMARKS.md section 1.4). The fixed form runs exactly that: a loop of
# `iterations` trips, each applying the body where the condition holds and keeping the state where it does not,
# so its results are those of the while loop (the condition is false once `iterations` is reached), with a trip
# count XLA knows and no host round trip. It costs the skipped trips' work where every episode of the batch
# would have stopped early. MJX calls `jax.lax.while_loop` through its solver module's name `jax`; while a
# fixed-loop function is traced, that name is a view of jax whose `lax.while_loop` is the fixed form.
@contextlib.contextmanager
def solver_while_loop(while_loop):
    """While inside (at trace time), MJX's constraint solver calls `while_loop(cond, body, init)` in place of
    `jax.lax.while_loop`: its module's name `jax` is a view of jax whose `lax.while_loop` is `while_loop`. One
    thread at a time (the CLI traces in a second thread), and a trace of mjx_step or mjx_forward in another
    thread waits meanwhile (_solver_traced); refuses to nest, or to run if MJX no longer calls jax through that
    name."""
    import mujoco.mjx._src.solver as solver_module

    lax = type("lax", (), {"__getattr__": lambda _, name: getattr(jax.lax, name),
                           "while_loop": staticmethod(while_loop)})()
    view = type("jax", (), {"__getattr__": lambda _, name: getattr(jax, name), "lax": lax})()
    with _SWAP:
        if solver_module.jax is not jax:
            raise RuntimeError("MJX's solver module does not call jax as envs/mjx_base.py expects (or a "
                               "solver_while_loop is already active)")
        solver_module.jax = view
        try:
            yield
        finally:
            solver_module.jax = jax


def _fixed_trip_while(trips: int):
    def while_loop(cond, body, init):
        if not hasattr(init, "solver_niter"):
            raise RuntimeError("newton_loop='fixed': a while loop other than MJX's Newton loop was met; MJX's "
                               "solver no longer runs as envs/mjx_base.py assumes")

        def trip(_, ctx):
            go = cond(ctx)
            return jax.tree.map(lambda new, old: jnp.where(go, new, old), body(ctx), ctx)

        return jax.lax.fori_loop(0, trips, trip, init)

    return while_loop


def _with_fixed_newton_loop(fn):
    """`fn(m, d)` (an MJX entry point), traced with MJX's Newton loop in the fixed form, as a jitted function."""

    def traced(m, d):
        with solver_while_loop(_fixed_trip_while(int(m.opt.iterations))):
            return fn(m, d)

    return jax.jit(traced)


mjx_step_fixed = _with_fixed_newton_loop(mjx.step)
mjx_forward_fixed = _with_fixed_newton_loop(mjx.forward)


def asset_path(xml: str) -> str:
    """The MJCF file `xml` that ships with brax (SPEC section 5)."""
    return os.path.join(os.path.dirname(brax.__file__), "envs", "assets", xml)


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Constraint-solver settings applied on top of the MJCF's <option>.

    A field left as None keeps the MJCF's value (MuJoCo's default where the
    MJCF sets none), so `SolverOptions()` is the reference physics. Each robot's
    `default_solver` lowers only what `experiments.physics` showed leaves the
    task's statistics unchanged (envs/README.md, "Solver options").
    """

    solver: int | None = None
    iterations: int | None = None
    ls_iterations: int | None = None
    eulerdamp: bool | None = None
    # how MJX runs its Newton loop, not a MuJoCo option: None or "while" (MJX's own while loop), "fixed" (a loop
    # of `iterations` trips with the same results; see "the Newton loop with a fixed trip count" above)
    newton_loop: str | None = None

    def __post_init__(self):
        if self.newton_loop not in (None, "while", "fixed"):
            raise ValueError(f"newton_loop: expected 'while' or 'fixed', got {self.newton_loop!r}")

    def apply(self, m: mujoco.MjModel) -> None:
        if self.solver is not None:
            m.opt.solver = self.solver
        if self.iterations is not None:
            m.opt.iterations = self.iterations
        if self.ls_iterations is not None:
            m.opt.ls_iterations = self.ls_iterations
        if self.eulerdamp is not None:
            bit = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
            if self.eulerdamp:
                m.opt.disableflags &= ~bit
            else:
                m.opt.disableflags |= bit


# The reference physics (SPEC section 5): brax's MJCF options untouched (Newton, the file's iterations,
# MuJoCo's default 50 line-search steps, tolerances and Euler damping on).
XML_SOLVER = SolverOptions()


def load_mj_model(xml: str, solver: SolverOptions = XML_SOLVER) -> mujoco.MjModel:
    m = mujoco.MjModel.from_xml_path(asset_path(xml))
    solver.apply(m)
    return m


def body_id(m: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)


def data_field(data: mjx.Data, name: str) -> jax.Array:
    """A Data field wherever this MJX keeps it: newer versions move JAX-only fields
    (cinert, cfrc_ext, ...) into `data._impl` and deprecate the old attribute."""
    impl = getattr(data, "_impl", None)
    if impl is not None and name in getattr(type(impl), "__dataclass_fields__", {}):
        return getattr(impl, name)
    return getattr(data, name)


def replace_data_field(data: mjx.Data, name: str, value: jax.Array) -> mjx.Data:
    """`data` with field `name` set, wherever this MJX keeps it (see `data_field`)."""
    impl = getattr(data, "_impl", None)
    if impl is not None and name in getattr(type(impl), "__dataclass_fields__", {}):
        return data.tree_replace({f"_impl.{name}": value})
    return data.replace(**{name: value})


def _like(new, old):
    """Cast `new`'s leaves to `old`'s dtypes, so step's output type equals reset's.

    With x64 on, MJX's collision returns int64 contact indices where freshly
    made data has int32; a scan carry must not change type.
    """
    return jax.tree.map(lambda n, o: n.astype(o.dtype) if n.dtype != o.dtype else n, new, old)


class MjxEnv(MetaEnv):
    """A MuJoCo robot on MJX, stepped `n_frames` physics steps per control step.

    Reset noise: qpos = init_qpos + U(-qpos_noise, qpos_noise); qvel is
    qvel_noise * N(0, 1) if `qvel_noise_normal`, else U(-qvel_noise, qvel_noise).
    """

    xml: str
    n_frames: int
    qpos_noise: float
    qvel_noise: float
    qvel_noise_normal: bool = False
    # the robot's root body; its position feeds rewards, observations and plots
    torso: str = "torso"
    # the robot's solver options when none are given: see envs/README.md, "Solver options"
    default_solver: SolverOptions = XML_SOLVER

    def __init__(self, solver: SolverOptions | None = None):
        self.solver = self.default_solver if solver is None else solver
        self.mj_model = self.load_model(self.solver)
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        self.timestep = float(self.mj_model.opt.timestep)
        self.dt = self.timestep * self.n_frames
        self.torso_id = body_id(self.mj_model, self.torso)
        self.init_qpos = jnp.asarray(self._init_qpos(self.mj_model))
        lo, hi = self.mj_model.actuator_ctrlrange.T
        self._ctrl_lo, self._ctrl_hi = jnp.asarray(lo), jnp.asarray(hi)
        # fresh data built once: make_data reads model fields with numpy, which a
        # vmapped (per-task) model cannot offer.
        self._data0 = mjx.make_data(self.mjx_model, impl="jax")
        assert self.mj_model.nu == self.ctrl_size, (self.name, self.mj_model.nu)

    # ---- hooks -------------------------------------------------------------
    @classmethod
    def load_model(cls, solver: SolverOptions) -> mujoco.MjModel:
        """The host model the env steps, with `solver` applied (brax's MJCF `xml` by default)."""
        return load_mj_model(cls.xml, solver)

    @property
    def ctrl_size(self) -> int:
        """Actuators the action drives through `ctrl` (the action itself, unless an env maps it)."""
        return self.action_size

    def _init_qpos(self, m: mujoco.MjModel) -> np.ndarray:
        return m.qpos0.copy()

    def task_model(self, task) -> mjx.Model:
        """The mjx.Model a task runs on; the shared model unless the task changes the physics."""
        del task
        return self.mjx_model

    def task_mj_model(self, task) -> mujoco.MjModel:
        """The host model of one (unbatched) task, for native-MuJoCo references."""
        del task
        return self.mj_model

    def _post_step(self, model: mjx.Model, data: mjx.Data) -> mjx.Data:
        """Quantities the observation needs beyond mjx.step (e.g. cfrc_ext)."""
        del model
        return data

    def _obs(self, data: mjx.Data, task) -> jax.Array:
        raise NotImplementedError

    def _reward_and_done(self, data0: mjx.Data, data: mjx.Data, action, task):
        """(reward, terminated) for the control step data0 -> data; action is clipped to [-1, 1]."""
        raise NotImplementedError

    # ---- MetaEnv -----------------------------------------------------------
    def ctrl(self, action: jax.Array) -> jax.Array:
        """Rescale a clipped action from [-1, 1] to the actuators' ctrl range."""
        a = jnp.clip(action, -1.0, 1.0)
        return self._ctrl_lo + 0.5 * (a + 1.0) * (self._ctrl_hi - self._ctrl_lo)

    def init_state(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Initial (qpos, qvel) with gym's reset noise."""
        k_pos, k_vel = jax.random.split(key)
        m = self.mj_model
        qpos = self.init_qpos + jax.random.uniform(
            k_pos, (m.nq,), minval=-self.qpos_noise, maxval=self.qpos_noise
        )
        if self.qvel_noise_normal:
            qvel = self.qvel_noise * jax.random.normal(k_vel, (m.nv,))
        else:
            qvel = jax.random.uniform(k_vel, (m.nv,), minval=-self.qvel_noise, maxval=self.qvel_noise)
        return qpos, qvel

    def reset_to(self, qpos: jax.Array, qvel: jax.Array, task) -> EnvState:
        """An episode of `task` starting from (qpos, qvel).

        MJX's forward pass writes normalised free-joint quaternions back into qpos (the reset
        noise leaves them off the unit sphere); native MuJoCo normalises only internally.
        """
        model = self.task_model(task)
        dtype = self._data0.qpos.dtype
        data = self._data0.replace(qpos=qpos.astype(dtype), qvel=qvel.astype(dtype))
        forward = mjx_forward_fixed if self.solver.newton_loop == "fixed" else mjx_forward
        data = self._post_step(model, forward(model, data))
        zero = jnp.zeros((), self._data0.qpos.dtype)
        return EnvState(
            obs=self._obs(data, task),
            reward=zero,
            terminated=jnp.zeros((), bool),
            physics=data,
        )

    def reset(self, key, task):
        qpos, qvel = self.init_state(key)
        return self.reset_to(qpos, qvel, task)

    def physics_step(self, model: mjx.Model, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """`n_frames` raw mjx.step calls at a fixed ctrl (the throughput floor)."""
        data = data.replace(ctrl=ctrl)
        step = mjx_step_fixed if self.solver.newton_loop == "fixed" else mjx_step
        return jax.lax.fori_loop(0, self.n_frames, lambda _, d: step(model, d), data)

    def step(self, state, action, task):
        model = self.task_model(task)
        action = jnp.clip(action, -1.0, 1.0)
        data0 = state.physics
        data = self._post_step(model, self.physics_step(model, data0, self.ctrl(action)))
        reward, terminated = self._reward_and_done(data0, data, action, task)
        new = EnvState(
            obs=self._obs(data, task),
            reward=jnp.asarray(reward, state.reward.dtype),
            terminated=jnp.asarray(terminated, bool),
            physics=data,
        )
        return _like(new, state)

    def task_position(self, state):
        return state.physics.xpos[self.torso_id, :2]


class PlanarMjxEnv(MjxEnv):
    """Robots in the x-z plane (cheetah, hopper, walker): plots show (x, z)."""

    def task_position(self, state):
        return state.physics.xpos[self.torso_id, jnp.array([0, 2])]


def fixed_task_banks(env, bank, num_train: int, num_test: int):
    """The fixed task set as both the training and the test bank (SPEC section 4: test = train)."""
    n = int(np.shape(jax.tree.leaves(bank)[0])[0])
    if num_train != n or num_test != n:
        raise ValueError(
            f"{env.name} has exactly {n} fixed tasks (test = train): "
            f"set num_train_tasks={n} and num_test_tasks={n} (got {num_train} and {num_test})"
        )
    return bank, bank
