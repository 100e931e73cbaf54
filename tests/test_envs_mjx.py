"""MJX meta-task environments (SPEC section 5, issue 3), checked against native MuJoCo.

Each environment compiles one program, `reset_to` + a scan of `env.step` over a
few random actions, shared by every test through `rollouts`. The x64 parity
check runs in a subprocess (this file run as a script), started when the module
begins so its compiles overlap with this process's; x64 never leaks into other
test modules.

Rewards and observations are recomputed here with numpy from the simulator
state, with the SPEC's constants written out, so they check the environments'
code rather than repeat it.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.base import take_task
from envs.mjx_base import data_field
from envs.registry import make_env

MJX_ENVS = [
    "cheetah-vel",
    "cheetah-dir",
    "cheetah-vel-sparse",
    "ant-dir",
    "humanoid-dir",
    "hopper-rand-params",
    "walker-rand-params",
]
# one environment per robot for the parity checks
ROBOT_ENVS = ["cheetah-vel", "ant-dir", "humanoid-dir", "hopper-rand-params", "walker-rand-params"]
# control dt (authors'), physics timestep, obs size, action size, H
SPEC = {
    "cheetah-vel": (0.05, 0.01, 20, 6, 200),
    "cheetah-dir": (0.05, 0.01, 20, 6, 200),
    "cheetah-vel-sparse": (0.05, 0.01, 20, 6, 64),
    "ant-dir": (0.05, 0.01, 27, 8, 200),
    "humanoid-dir": (0.015, 0.003, 376, 17, 200),
    "hopper-rand-params": (0.016, 0.002, 11, 3, 200),
    "walker-rand-params": (0.016, 0.002, 17, 6, 200),
}
ROOT_HEIGHT = 1.25  # brax's hopper and walker put rootz at the torso's initial height
F32_STEPS, X64_STEPS = 5, 20
FIELDS = ("qpos", "qvel", "ctrl", "xpos", "xipos", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")

slow = pytest.mark.slow


# ---- shared pieces ------------------------------------------------------------------------------
def snapshot(data) -> dict:
    return {f: data_field(data, f) for f in FIELDS}


def _avals(tree):
    return jax.tree.map(lambda x: (x.shape, x.dtype, x.aval.weak_type), tree)


def make_rollout(env):
    """jit(task, qpos, qvel, actions[T]) -> dict of [T + 1, ...] arrays (index 0: the reset)."""

    def rollout(task, qpos, qvel, actions):
        s0 = env.reset_to(qpos, qvel, task)

        def body(s, a):
            s1 = env.step(s, a, task)
            # step must return reset's exact type, or scans carry-convert and jits recompile
            assert _avals(s1) == _avals(s), "step's output type differs from reset's"
            return s1, s1

        _, traj = jax.lax.scan(body, s0, actions)
        both = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), s0, traj)
        return dict(snapshot(both.physics), obs=both.obs, reward=both.reward, terminated=both.terminated)

    return jax.jit(rollout)


class Rollouts:
    """One environment, one compiled rollout, one task bank and one initial state per name."""

    def __init__(self):
        self._cache = {}

    def __call__(self, name):
        if name not in self._cache:
            env = make_env(name)
            key = jax.random.PRNGKey(7)
            if env.fixed_tasks:
                bank = env.task_banks(key, 2, 2)[0]
            else:
                bank = env.sample_tasks(jax.random.fold_in(key, 1), 4)
            qpos, qvel = env.init_state(jax.random.fold_in(key, 2))
            shape = (F32_STEPS, env.action_size)
            actions = np.asarray(jax.random.uniform(jax.random.fold_in(key, 3), shape, minval=-1, maxval=1))
            self._cache[name] = (env, make_rollout(env), bank, qpos, qvel, actions)
        return self._cache[name]

    def run(self, name, task=None, qpos=None, qvel=None, actions=None):
        env, fn, bank, q0, v0, a0 = self(name)
        task = take_task(bank, 0) if task is None else task
        qpos, qvel = q0 if qpos is None else qpos, v0 if qvel is None else qvel
        out = fn(task, qpos, qvel, a0 if actions is None else actions)
        return {k: np.asarray(v, np.float64) for k, v in out.items()}


@pytest.fixture(scope="module")
def rollouts():
    return Rollouts()


def native_rollout(env, m: mujoco.MjModel, qpos, qvel, actions) -> dict:
    """mj_step on the host from (qpos, qvel); the same snapshot fields as `make_rollout`."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
    # MJX stores the normalised quaternions its forward pass uses; MuJoCo keeps them as given
    mujoco.mj_normalizeQuat(m, d.qpos)
    mujoco.mj_forward(m, d)
    lo, hi = m.actuator_ctrlrange.T
    snaps = []

    def snap():
        mujoco.mj_rnePostConstraint(m, d)  # cfrc_ext; touches no state
        snaps.append({f: np.array(getattr(d, f)) for f in FIELDS})

    snap()
    for a in np.asarray(actions, np.float64):
        d.ctrl[:] = lo + 0.5 * (np.clip(a, -1, 1) + 1) * (hi - lo)
        for _ in range(env.n_frames):
            mujoco.mj_step(m, d)
        snap()
    return {f: np.stack([s[f] for s in snaps]) for f in FIELDS}


def task_params(env, task) -> dict:
    return {k: np.asarray(v, np.float64) for k, v in vars(task).items() if k not in ("scale", "model")}


def spec_obs(name, S, t):
    """The SPEC observation at step t of snapshot dict S."""
    qpos, qvel = S["qpos"][t], S["qvel"][t]
    if name.startswith("cheetah"):
        return np.concatenate([qpos[1:], qvel, S["xpos"][t, 1]])  # body 1 is the torso
    if name == "ant-dir":
        return np.concatenate([qpos[2:], qvel])
    if name == "humanoid-dir":
        parts = [qpos[2:], qvel, S["cinert"][t], S["cvel"][t], S["qfrc_actuator"][t], S["cfrc_ext"][t]]
        return np.concatenate([np.ravel(p) for p in parts])
    pos = qpos[1:].copy()
    pos[0] = qpos[1] + ROOT_HEIGHT
    return np.concatenate([pos, np.clip(qvel, -10, 10)])


def spec_reward_done(name, S, t, action, task, body_mass=None):
    """SPEC section 5's reward and termination for the control step t - 1 -> t."""
    a = np.clip(action, -1, 1)
    qpos, prev = S["qpos"][t], S["qpos"][t - 1]
    if name.startswith("cheetah"):
        vx = (qpos[0] - prev[0]) / 0.05
        ctrl = 0.05 * np.sum(a**2)
        if name == "cheetah-vel":
            return -abs(vx - task["velocity"]) - ctrl, False
        if name == "cheetah-vel-sparse":
            err = abs(vx - task["velocity"])
            return (2 - err if err <= 0.5 else 0.0) - ctrl, False
        return task["direction"] * vx - ctrl, False
    if name == "ant-dir":
        goal = np.array([np.cos(task["angle"]), np.sin(task["angle"])])
        progress = np.dot(S["xpos"][t, 1, :2] - S["xpos"][t - 1, 1, :2], goal) / 0.05
        return progress + 1 - 0.5 * np.sum(a**2), not 0.2 <= qpos[2] <= 1.0
    if name == "humanoid-dir":
        goal = np.array([np.cos(task["angle"]), np.sin(task["angle"])])

        def com(i):
            return (body_mass[:, None] * S["xipos"][i]).sum(0) / body_mass.sum()

        forward = 0.25 * np.dot(goal, com(t)[:2] - com(t - 1)[:2]) / 0.003
        impact = min(5e-7 * np.sum(S["cfrc_ext"][t] ** 2), 10)
        return forward + 5 - 0.1 * np.sum(S["ctrl"][t] ** 2) - impact, not 1.0 <= qpos[2] <= 2.0
    reward = (qpos[0] - prev[0]) / 0.016 + 1 - 1e-3 * np.sum(a**2)
    z, angle = qpos[1] + ROOT_HEIGHT, qpos[2]
    if name == "hopper-rand-params":
        state = np.concatenate([qpos, S["qvel"][t]])
        finite = np.isfinite(state).all() and (np.abs(state[2:]) < 100).all()
        healthy = finite and z > 0.7 and abs(angle) < 0.2
    else:
        healthy = 0.8 < z < 2.0 and abs(angle) < 1.0
    return reward, not healthy


# ---- the x64 worker (this file as a script) ------------------------------------------------------
def x64_parity(name: str) -> dict:
    """Max |env - native| over X64_STEPS control steps, float64 throughout."""
    env = make_env(name)
    key = jax.random.PRNGKey(3)
    bank = env.sample_tasks(jax.random.fold_in(key, 1), 2)
    task = take_task(bank, 1)
    qpos, qvel = env.init_state(jax.random.fold_in(key, 2))
    actions = np.random.default_rng(0).uniform(-1, 1, (X64_STEPS, env.action_size))
    ours = {k: np.asarray(v) for k, v in make_rollout(env)(task, qpos, qvel, actions).items()}
    m = env.task_mj_model(task)
    ref = native_rollout(env, m, qpos, qvel, actions)
    params = task_params(env, task)
    obs_err = max(
        np.max(np.abs(ours["obs"][t] - spec_obs(name, ref, t)) / (1 + np.abs(spec_obs(name, ref, t))))
        for t in range(X64_STEPS + 1)
    )
    steps = range(1, X64_STEPS + 1)
    rewards = [spec_reward_done(name, ref, t, actions[t - 1], params, m.body_mass) for t in steps]
    return {
        "dtype": str(ours["qpos"].dtype),
        "qpos": float(np.max(np.abs(ours["qpos"] - ref["qpos"]))),
        "qvel": float(np.max(np.abs(ours["qvel"] - ref["qvel"]))),
        "obs_rel": float(obs_err),
        "reward": float(np.max(np.abs(ours["reward"][1:] - np.array([r for r, _ in rewards])))),
        "done_match": bool(np.array_equal(ours["terminated"][1:], np.array([d for _, d in rewards]))),
        "max_cfrc_ext": float(np.abs(ref["cfrc_ext"]).max()),
    }


def _x64_main(names):
    jax.config.update("jax_enable_x64", True)
    for name in names:
        print(json.dumps({name: x64_parity(name)}), flush=True)


@pytest.fixture(scope="module", autouse=True)
def x64_worker(request):
    """Start the x64 subprocess early if any x64 test was selected."""
    if not any("x64" in item.name for item in request.session.items):
        yield None
        return
    from tests.conftest import start_worker, stop_workers  # not at the top: this file also runs as the worker

    proc = start_worker(os.path.abspath(__file__), ROBOT_ENVS)
    yield proc
    stop_workers([proc])


@pytest.fixture(scope="module")
def x64_results(x64_worker):
    from tests.conftest import worker_results

    return worker_results(x64_worker, timeout=900)


# ---- tests: static facts (no compile) --------------------------------------------------------------
@pytest.mark.parametrize("name", MJX_ENVS)
def test_sizes_dt_and_flags(name):
    env = make_env(name)
    dt, timestep, obs_size, action_size, horizon = SPEC[name]
    assert env.timestep == pytest.approx(timestep) and env.dt == pytest.approx(dt)
    assert (env.obs_size, env.action_size, env.episode_length) == (obs_size, action_size, horizon)
    assert env.mj_model.nu == action_size
    assert env.use_next_obs_in_context == name.endswith("rand-params")
    assert env.fixed_tasks == (name in ("cheetah-dir", "ant-dir"))
    assert env.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER


# SPEC section 5: each robot's default is the reference physics (the MJCF's <option>, Euler damping on)
# with fewer solver iterations and line-search steps, the fewest that `experiments.physics` found inside
# the reference's own spread (envs/README.md, "Solver options"): (iterations, ls_iterations)
CHOSEN_SOLVER = {
    "cheetah-vel": (4, 4),
    "ant-dir": (4, 8),
    "humanoid-dir": (4, 8),
    "hopper-rand-params": (1, 8),
    "walker-rand-params": (4, 8),
    # MetaWorld's Sawyer arm (envs/metaworld.py): the MJCF's 50 and 50, lowered by experiments.physics
    "reach": (8, 8),
    "reach-wall": (8, 8),
}


@pytest.mark.parametrize("name", ROBOT_ENVS + ["reach", "reach-wall"])
def test_default_solver_lowers_only_iterations(name):
    from envs.mjx_base import XML_SOLVER

    env = make_env(name)
    opt, ref = env.mj_model.opt, type(env).load_model(XML_SOLVER).opt
    assert not opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP, "Euler damping must stay on"
    assert opt.solver == ref.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert (opt.iterations, opt.ls_iterations) == CHOSEN_SOLVER[name]
    assert opt.iterations <= ref.iterations and opt.ls_iterations <= ref.ls_iterations
    lowered = {"iterations", "ls_iterations"}
    fields = [f for f in dir(ref) if not f.startswith("_") and not callable(getattr(ref, f))]
    assert len(fields) > 20, fields  # MjOption's fields were found: the loop below checks something
    for f in set(fields) - lowered:
        np.testing.assert_array_equal(getattr(opt, f), getattr(ref, f), err_msg=f)


def test_tasks_share_their_robots_solver():
    """cheetah-dir and cheetah-vel-sparse run on cheetah-vel's physics."""
    ref = make_env("cheetah-vel").mj_model.opt
    for name in ("cheetah-dir", "cheetah-vel-sparse"):
        opt = make_env(name).mj_model.opt
        assert (opt.iterations, opt.ls_iterations, opt.disableflags) == (ref.iterations, ref.ls_iterations,
                                                                          ref.disableflags)


def test_task_ranges():
    key = jax.random.PRNGKey(0)
    v = np.asarray(make_env("cheetah-vel").sample_tasks(key, 500).velocity)
    assert v.min() >= 0 and v.max() <= 2 and v.max() > 1.9 and v.min() < 0.1
    v = np.asarray(make_env("cheetah-vel-sparse").sample_tasks(key, 500).velocity)
    assert v.min() >= 0 and v.max() <= 3 and v.max() > 2.9
    a = np.asarray(make_env("humanoid-dir").sample_tasks(key, 500).angle)
    assert a.min() >= 0 and a.max() < 2 * np.pi and a.max() > 6.0
    d = np.asarray(make_env("cheetah-dir").sample_tasks(key, 50).direction)
    assert set(d.tolist()) == {-1.0, 1.0}
    a = np.asarray(make_env("ant-dir").sample_tasks(key, 50).angle)
    assert np.allclose(np.sort(np.unique(a)), [0.0, np.pi])


@pytest.mark.parametrize(
    "name,field,values", [("cheetah-dir", "direction", [-1, 1]), ("ant-dir", "angle", [0, np.pi])]
)
def test_fixed_tasks_test_equals_train(name, field, values):
    env = make_env(name)
    train, test = env.task_banks(jax.random.PRNGKey(0), 2, 2)
    np.testing.assert_allclose(getattr(train, field), values, atol=1e-6)
    np.testing.assert_array_equal(getattr(train, field), getattr(test, field))
    with pytest.raises(ValueError, match="num_train_tasks=2"):
        env.task_banks(jax.random.PRNGKey(0), 5, 2)


def test_banks_stack_across_seeds_and_index_in_jit():
    env = make_env("hopper-rand-params")
    banks = [env.task_banks(jax.random.PRNGKey(s), 3, 2)[0] for s in range(2)]
    assert jax.tree.structure(banks[0]) == jax.tree.structure(banks[1])
    stacked = jax.tree.map(lambda *x: np.stack(x), *banks)
    assert all(x.shape[:2] == (2, 3) for x in jax.tree.leaves(stacked))
    one = jax.jit(take_task)(banks[1], jnp.int32(2))
    np.testing.assert_array_equal(one.model["body_mass"], banks[1].model["body_mass"][2])


def test_nested_jit_mjx_step_computes_what_mjx_step_does(monkeypatch):
    """The envs call mjx.step and mjx.forward as nested jits (envs/mjx_base.py: traced once, their batching
    cached, which shortens the trainer's lowering); compiled, a vmapped reset and 3 control steps give the raw
    calls' results bit for bit, and the nested program's jaxpr holds the calls as jit equations."""
    import envs.mjx_base as mjx_base
    from mujoco import mjx

    env = make_env("cheetah-vel")
    task = take_task(env.task_banks(jax.random.PRNGKey(0), 2, 1)[0], 0)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (3, 2, env.action_size), minval=-1.0, maxval=1.0)

    def run(keys, actions):
        def one(key, acts):
            state = env.reset(key, task)
            state, _ = jax.lax.scan(lambda s, a: (env.step(s, a, task), None), state, acts)
            return state.obs, state.reward, state.physics.qpos, state.physics.qacc_warmstart

        return jax.vmap(one, in_axes=(0, 1))(keys, actions)

    eqns = jax.make_jaxpr(run)(keys, actions).jaxpr.eqns
    names = set()

    def walk(eqs):
        for e in eqs:
            if e.primitive.name in ("pjit", "jit"):
                names.add(e.params["name"])
            for sub in jax.extend.core.jaxprs_in_params(e.params):
                walk(sub.eqns)

    walk(eqns)
    assert {"step", "forward"} <= names
    nested = jax.jit(run)(keys, actions)
    monkeypatch.setattr(mjx_base, "mjx_step", mjx.step)
    monkeypatch.setattr(mjx_base, "mjx_forward", mjx.forward)
    raw = jax.jit(run)(keys, actions)
    for a, b in zip(nested, raw):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_newton_loop_option_is_checked():
    from envs.mjx_base import SolverOptions

    assert SolverOptions(newton_loop="fixed").newton_loop == "fixed"
    with pytest.raises(ValueError, match="newton_loop: expected 'while' or 'fixed'"):
        SolverOptions(newton_loop="scan")


def test_a_trace_of_the_while_form_waits_for_a_fixed_form_trace_in_another_thread():
    """The solver's lock (envs/mjx_base.py): while one thread is inside solver_while_loop (tracing a fixed-loop
    function), another thread's trace of an entry point wrapped as mjx_step and mjx_forward are waits, then sees
    jax itself rather than the view with the fixed loop."""
    import threading
    import time

    import mujoco.mjx._src.solver as solver_module

    from envs import mjx_base

    seen = []
    probe = jax.jit(mjx_base._solver_traced(lambda x: (seen.append(solver_module.jax is jax), x + 1)[1]))
    other = threading.Thread(target=lambda: probe(jnp.zeros(2)))
    with mjx_base.solver_while_loop(lambda cond, body, init: init):
        other.start()
        time.sleep(0.5)
        assert seen == [] and other.is_alive()  # it waits for the lock
    other.join(timeout=60)
    assert seen == [True]


@slow
def test_fixed_newton_loop_gives_the_while_loops_results_with_known_trip_counts():
    """`newton_loop="fixed"` (envs/mjx_base.py): a vmapped reset and 6 control steps of 4 episodes give the
    while loop's states bit for bit; the compiled program's Newton loops (the step's and the reset's forward) are
    the only while loops without a known trip count, and the fixed form leaves none."""
    import dataclasses

    base = make_env("cheetah-vel")
    fixed = type(base)(solver=dataclasses.replace(base.solver, newton_loop="fixed"))
    tasks = base.sample_tasks(jax.random.PRNGKey(1), 4)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (6, 4, base.action_size), minval=-1.0, maxval=1.0)

    def program(env):
        def run(key):
            state = jax.vmap(env.reset)(jax.random.split(key, 4), tasks)
            state, _ = jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a, tasks), None), state, actions)
            return state

        return jax.jit(run)

    out, unknown = {}, {}
    for name, env in (("while", base), ("fixed", fixed)):
        compiled = program(env).lower(jax.random.PRNGKey(0)).compile()
        whiles = [line for line in compiled.as_text().splitlines() if " while(" in line]
        unknown[name] = sum("known_trip_count" not in line for line in whiles)
        out[name] = compiled(jax.random.PRNGKey(0))
    assert unknown == {"while": 2, "fixed": 0}
    import mujoco.mjx._src.solver as solver_module

    assert solver_module.jax is jax  # the view is gone once traced
    for a, b in zip(jax.tree.leaves(out["while"]), jax.tree.leaves(out["fixed"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("name", ["cheetah-vel", "ant-dir", "humanoid-dir", "hopper-rand-params"])
def test_reset_noise(name):
    env = make_env(name)
    qpos, qvel = jax.jit(jax.vmap(env.init_state))(jax.random.split(jax.random.PRNGKey(0), 4000))
    dq = np.asarray(qpos) - np.asarray(env.init_qpos)
    qvel = np.asarray(qvel)
    noise = {"cheetah-vel": 0.1, "ant-dir": 0.1, "humanoid-dir": 0.01, "hopper-rand-params": 0.005}[name]
    assert np.abs(dq).max() <= noise and np.abs(dq).max() > 0.95 * noise
    if name in ("cheetah-vel", "ant-dir"):  # qvel + 0.1 N(0, 1)
        assert np.std(qvel) == pytest.approx(0.1, rel=0.05)
    else:
        assert np.abs(qvel).max() <= noise and np.abs(qvel).max() > 0.95 * noise
    if name == "ant-dir":  # brax's standing pose from the MJCF's init_qpos
        np.testing.assert_allclose(env.init_qpos[:3], [0, 0, 0.55])


@pytest.mark.parametrize("name", ["hopper-rand-params", "walker-rand-params"])
def test_rand_params_fields_and_set_const(name):
    from envs import rand_params as rp
    from envs.mjx_base import load_mj_model

    env = make_env(name)
    bank = env.sample_tasks(jax.random.PRNGKey(0), 3)
    base = env.mj_model
    for field, b in rp.SCALED_FIELDS.items():
        scale = np.asarray(bank.scale[field], np.float64)
        assert scale.shape == (3,) + getattr(base, field).shape
        assert scale.min() >= b**-3 * (1 - 1e-6) and scale.max() <= b**3 * (1 + 1e-6)
        assert len(np.unique(scale)) == scale.size  # one draw per element
        np.testing.assert_allclose(bank.model[field], getattr(base, field) * scale, rtol=1e-6)
    for i in range(3):
        # an independent host build: the MJCF, the same solver options, scaled, then mj_setConst
        m = load_mj_model(env.xml, env.solver)
        for field in rp.SCALED_FIELDS:
            getattr(m, field)[:] = getattr(m, field) * np.asarray(bank.scale[field][i], np.float64)
        unset = {f: np.array(getattr(m, f)) for f in rp.DERIVED_FIELDS}
        mujoco.mj_setConst(m, mujoco.MjData(m))
        for field in rp.MODEL_FIELDS:
            want = getattr(m, field)
            np.testing.assert_allclose(bank.model[field][i], want, rtol=2e-6, atol=1e-7, err_msg=field)
        assert any(not np.allclose(unset[f], getattr(m, f)) for f in ("body_invweight0", "dof_invweight0"))


def test_rand_params_derived_list_is_complete():
    """Every model array that mj_setConst changes under rescaling, and MJX carries, is in the bank."""
    import copy

    from envs import rand_params as rp

    env = make_env("walker-rand-params")
    scale = {f: 1.5 * np.ones(getattr(env.mj_model, f).shape) for f in rp.SCALED_FIELDS}
    scaled = copy.copy(env.mj_model)
    for f in rp.SCALED_FIELDS:
        getattr(scaled, f)[:] *= scale[f]
    built = env.build_mj_model(scale)
    mjx_fields = {f for f in dir(env.mjx_model) if isinstance(getattr(env.mjx_model, f, None), jax.Array)}
    changed = {
        f
        for f in dir(built)
        if not f.startswith("_")
        and isinstance(getattr(built, f, None), np.ndarray)
        and getattr(built, f).shape == getattr(scaled, f).shape
        and not np.array_equal(getattr(built, f), getattr(scaled, f))
    }
    assert changed, "mj_setConst changed nothing: the check is void"
    missing = {f for f in changed if f in mjx_fields} - set(rp.MODEL_FIELDS)
    assert not missing, missing


# ---- tests: compiled rollouts (float32) ------------------------------------------------------------
@slow
@pytest.mark.parametrize("name", MJX_ENVS)
def test_obs_and_rewards_follow_spec(rollouts, name):
    env, _, bank, _, _, actions = rollouts(name)
    out = rollouts.run(name)
    task = task_params(env, take_task(bank, 0))
    assert out["obs"].shape == (F32_STEPS + 1, env.obs_size)
    assert np.isfinite(out["obs"]).all()
    for t in range(F32_STEPS + 1):
        np.testing.assert_allclose(out["obs"][t], spec_obs(name, out, t), rtol=1e-6, atol=1e-6)
    mass = np.asarray(env.task_mj_model(take_task(bank, 0)).body_mass)
    for t in range(1, F32_STEPS + 1):
        reward, done = spec_reward_done(name, out, t, actions[t - 1], task, mass)
        assert out["reward"][t] == pytest.approx(reward, rel=1e-4, abs=1e-3), t
        assert bool(out["terminated"][t]) == done


@slow
@pytest.mark.parametrize("name", ROBOT_ENVS)
def test_parity_float32(rollouts, name):
    env, _, bank, qpos, qvel, actions = rollouts(name)
    task = take_task(bank, 1)  # rand-params: a rescaled model, built on the host the same way
    out = rollouts.run(name, task=task)
    ref = native_rollout(env, env.task_mj_model(task), qpos, qvel, actions)
    assert np.max(np.abs(out["qpos"] - ref["qpos"])) < 1e-3
    assert np.max(np.abs(out["qvel"] - ref["qvel"])) < 1e-3


@slow
@pytest.mark.parametrize("name", [n for n in MJX_ENVS if not n.endswith("rand-params")])
def test_tasks_change_rewards_not_dynamics(rollouts, name):
    env, _, bank, _, _, _ = rollouts(name)
    t0, t1 = take_task(bank, 0), take_task(bank, 1)
    if name == "cheetah-vel-sparse":  # from rest, only a target near 0 pays the sparse bonus
        t0, t1 = t0.replace(velocity=jnp.float32(0.0)), t1.replace(velocity=jnp.float32(3.0))
    a, b = rollouts.run(name, task=t0), rollouts.run(name, task=t1)
    np.testing.assert_array_equal(a["qpos"], b["qpos"])
    assert np.max(np.abs(a["reward"][1:] - b["reward"][1:])) > 1e-2
    again = rollouts.run(name, task=t0)
    for k in a:
        np.testing.assert_array_equal(a[k], again[k])


@slow
@pytest.mark.parametrize("name", ["hopper-rand-params", "walker-rand-params"])
def test_rand_params_change_dynamics(rollouts, name):
    env, _, bank, _, _, _ = rollouts(name)
    a, b = rollouts.run(name, task=take_task(bank, 0)), rollouts.run(name, task=take_task(bank, 1))
    assert np.max(np.abs(a["qpos"][-1] - b["qpos"][-1])) > 1e-3
    again = rollouts.run(name, task=take_task(bank, 0))
    for k in a:
        np.testing.assert_array_equal(a[k], again[k])
    # unit scales reproduce the unmodified model; a heavier torso moves differently
    ones = {f: np.ones((1,) + np.shape(s)[1:], np.float32) for f, s in bank.scale.items()}
    heavy = {f: s.copy() for f, s in ones.items()}
    heavy["body_mass"][0, env.torso_id] = 1.5**3
    unit, heavier = (take_task(env.tasks_from_scales(s), 0) for s in (ones, heavy))
    for f in unit.model:
        np.testing.assert_allclose(unit.model[f], getattr(env.mjx_model, f), rtol=1e-6, err_msg=f)
    u, h = rollouts.run(name, task=unit), rollouts.run(name, task=heavier)
    assert np.max(np.abs(u["qpos"][-1] - h["qpos"][-1])) > 1e-3
    assert np.max(np.abs(u["qpos"][1] - h["qpos"][1])) > 0  # from the first step on


def _unhealthy_starts(env, name):
    """States that break one health condition each and still break it one control step later.

    A torso pushed into the floor bounces back within a step, so low starts fold the legs
    instead (the ant's torso sphere cannot sink below 0.25 without penetrating).
    """
    q0 = np.asarray(env.init_qpos, np.float32)

    def q(**changes):
        out = q0.copy()
        for i, v in changes.items():
            out[int(i[1:])] = v
        return out

    if name == "ant-dir":
        starts = [q(i2=1.15)]  # z > 1.0
    elif name == "humanoid-dir":
        starts = [q(i2=2.15), q(i2=0.9)]  # z > 2, z < 1 (still 0.98 after the floor's push)
    elif name == "hopper-rand-params":  # |angle| > 0.2; folded legs, z 0.4 < 0.7
        starts = [q(i2=0.3), q(i1=-0.85, i3=-2.6, i4=-2.6)]
    else:  # |angle| > 1; z 2.15 > 2; folded legs, z 0.4 < 0.8
        starts = [q(i2=1.2), q(i1=0.9), q(i1=-0.85, i3=-2.6, i4=-2.6, i6=-2.6, i7=-2.6)]
    return [(s, np.zeros(env.mj_model.nv, np.float32)) for s in starts]


@slow
@pytest.mark.parametrize("name", ["ant-dir", "humanoid-dir", "hopper-rand-params", "walker-rand-params"])
def test_unhealthy_terminates(rollouts, name):
    env, *_ = rollouts(name)
    healthy = rollouts.run(name)
    assert not healthy["terminated"][1], "a fresh episode ended on its first step"
    for qpos, qvel in _unhealthy_starts(env, name):
        out = rollouts.run(name, qpos=qpos, qvel=qvel)
        assert out["terminated"][1], qpos
    if name == "hopper-rand-params":  # a state component beyond 100, and a non-finite state
        q = np.asarray(env.init_qpos, np.float32)
        for bad in (150.0, np.nan):
            v = np.zeros(env.mj_model.nv, np.float32)
            v[3] = bad
            assert rollouts.run(name, qpos=q, qvel=v)["terminated"][1], bad


@slow
def test_cheetah_never_terminates(rollouts):
    env, *_ = rollouts("cheetah-vel")
    flipped = np.array(env.init_qpos, np.float32)
    flipped[1:3] = (-0.5, 3.0)  # sunk and upside down
    assert not rollouts.run("cheetah-vel", qpos=flipped)["terminated"].any()


# ---- tests: x64 parity (subprocess) ----------------------------------------------------------------
@slow
@pytest.mark.parametrize("name", ROBOT_ENVS)
def test_parity_x64(x64_results, name):
    r = x64_results[name]
    assert r["dtype"] == "float64"
    assert r["qpos"] < 1e-8 and r["qvel"] < 1e-8, r
    assert r["obs_rel"] < 1e-8, r  # cfrc_ext, cinert, ... from MJX equal native MuJoCo's
    if name == "humanoid-dir":
        assert r["max_cfrc_ext"] > 100, "no contact in the rollout: cfrc_ext went unchecked"
    assert r["reward"] < 1e-6, r  # the SPEC formula on native MuJoCo's state
    assert r["done_match"], r


if __name__ == "__main__":
    _x64_main(sys.argv[1:])


def test_newton_loop_config_field_builds_the_env_with_it_and_refuses_what_it_cannot_do():
    """`newton_loop` (config field): experiments.train builds the MuJoCo env with that Newton loop; validation
    refuses an env built with the other form, a pure-JAX env with `fixed`, and an unknown form, naming the field."""
    from experiments.train import build_parser, setup
    from globex_jax.config import ConfigError, make_config, validate

    exp, _, _ = setup(build_parser().parse_args(
        ["--env", "cheetah-vel", "--preset", "tiny", "--set", "newton_loop=fixed", "--out", "unused"]))
    assert exp.env.solver.newton_loop == "fixed" and exp.env.solver.iterations == exp.env.default_solver.iterations
    exp, _, _ = setup(build_parser().parse_args(["--env", "cheetah-vel", "--preset", "tiny", "--out", "unused"]))
    assert exp.env.solver.newton_loop is None  # MJX's own while loop
    fixed = make_config("cheetah-vel", "globex", "tiny", {"newton_loop": "fixed"})
    with pytest.raises(ConfigError, match=r"newton_loop: the config asks for 'fixed' but the environment was "
                                          r"built with 'while'"):
        validate(fixed, exp.env)
    with pytest.raises(ConfigError, match="newton_loop: got 'scan'; allowed: while, fixed"):
        validate(make_config("cheetah-vel", "globex", "tiny", {"newton_loop": "scan"}), exp.env)
    from envs.point_robot import PointRobot

    with pytest.raises(ConfigError, match="newton_loop: point-robot has no MuJoCo constraint solver"):
        validate(make_config("point-robot", "globex", "tiny", {"newton_loop": "fixed"}), PointRobot())
    with pytest.raises(ValueError, match="newton_loop: point-robot has no MuJoCo constraint solver"):
        make_env("point-robot", "fixed")
    with pytest.raises(ValueError, match="newton_loop: expected one of while, fixed, got 'scan'"):
        make_env("cheetah-vel", "scan")
    from envs.registry import NEWTON_LOOPS
    from globex_jax.config import NEWTON_LOOPS as CONFIG_NEWTON_LOOPS

    assert CONFIG_NEWTON_LOOPS == NEWTON_LOOPS  # the config's choices are the registry's (kept apart: layering)
