"""MetaWorld reach and reach-wall on MJX (envs/metaworld.py), checked against native MuJoCo and native Meta-World.

The fast tests need no MJX compile: sizes, presets, goal sampling, the model's changes, the reward and success
against hand-computed cases, the quaternion against scipy, and the success_rate metric. The slow ones compile:
- one float32 rollout of `reach` (a scan of env.step over fixed actions, vmapped over episodes), against
  `native_episode` (mj_step of the project's MuJoCo on the env's own model, Meta-World's procedure written out
  with numpy in envs/metaworld.py, apart from the JAX env) and, where scripts/metaworld_venv.sh has built it,
  against native Meta-World itself (on the MJCF's solver options, Meta-World's own);
- the same in x64 for reach and reach-wall, in a subprocess (this file run as a script) started when the
  module begins, so its compiles overlap this process's;
- one tiny training epoch through the CLI, also started when the module begins.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.metaworld import native_episode
from envs.mjx_base import XML_SOLVER
from envs.registry import make_env

slow = pytest.mark.slow
NAMES = ("reach", "reach-sparse", "reach-wall", "reach-wall-sparse")
# The env that the CLI epoch below trains through the real trainer: reach-wall's model is reach's with the wall
# added, and the -sparse reward is checked by hand above, so one epoch covers the family's training path.
# (tests/test_smoke_training.py counts this file as the smoke test of every name in NAMES.)
CLI_ENV = "reach-wall-sparse"
NATIVE_NAMES = {"reach": "reach-v3", "reach-wall": "reach-wall-v3"}
METAWORLD_PYTHON = os.path.join(os.environ.get("METAWORLD_VENV", os.path.expanduser(
    "~/.cache/globex-jax/metaworld-venv")), "bin", "python")
NO_METAWORLD = f"native Meta-World absent: build it with `bash scripts/metaworld_venv.sh` ({METAWORLD_PYTHON})"
WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "metaworld_native_worker.py")
EPISODES, STEPS = 3, 150
# Meta-World's constants, written out
HAND_INIT = np.array([0.0, 0.6, 0.2])
HAND_LOW, HAND_HIGH = np.array([-0.5, 0.40, 0.05]), np.array([0.5, 1.0, 0.5])
OBS_LO, OBS_HI = np.r_[-0.525, 0.348, -0.0525, -1.0], np.r_[0.525, 1.025, 0.7, 1.0]
GOALS = {"reach": ((-0.1, 0.8, 0.05), (0.1, 0.9, 0.3)), "reach-wall": ((-0.05, 0.85, 0.05), (0.05, 0.9, 0.3))}
OBJS = {"reach": ((-0.1, 0.6, 0.02), (0.1, 0.7, 0.02)), "reach-wall": ((-0.05, 0.6, 0.015), (0.05, 0.65, 0.015))}


@pytest.fixture(scope="module")
def envs():
    return {name: make_env(name) for name in NAMES}


# ---- the fixed episodes and the two native references ---------------------------------------------------------
def fixed_episodes(env, key=7):
    """EPISODES tasks and actions [EPISODES, STEPS, 4]: all but the last head for the goal for 40 steps (noisy),
    then dither; the last is uniform random."""
    tasks = env.sample_tasks(jax.random.PRNGKey(key), EPISODES)
    rng = np.random.default_rng(key)
    goal = np.asarray(tasks.goal, np.float64)
    actions = rng.uniform(-1, 1, (EPISODES, STEPS, 4))
    for i in range(EPISODES - 1):
        v = (goal[i] - HAND_INIT) / (0.01 * 40)
        actions[i, :40, :3] = np.clip(v + rng.uniform(-0.2, 0.2, (40, 3)), -1, 1)
        actions[i, 40:, :3] = rng.uniform(-0.1, 0.1, (STEPS - 40, 3))
    rand_vecs = np.concatenate([np.asarray(tasks.obj_init, np.float64), goal], 1)
    return tasks, rand_vecs, actions


def native_metaworld(name, rand_vecs, actions) -> dict:
    """Native Meta-World's episodes (tests/metaworld_native_worker.py in its own virtualenv)."""
    with tempfile.TemporaryDirectory() as td:
        src, dst = os.path.join(td, "in.npz"), os.path.join(td, "out.npz")
        np.savez(src, env=NATIVE_NAMES[name], rand_vecs=rand_vecs, actions=actions)
        subprocess.run([METAWORLD_PYTHON, WORKER, src, dst], check=True, capture_output=True, timeout=600)
        return dict(np.load(dst))


def make_rollout(env):
    """jit(tasks, actions [n, T, 4]) -> obs [n, T + 1, 39] (the reset's first), reward and success [n, T]."""
    from envs.base import compiler_options

    def episode(task, actions):
        s0 = env.reset(jax.random.PRNGKey(0), task)

        def body(s, a):
            s = env.step(s, a, task)
            return s, (s.obs, s.reward, s.info["success"])

        _, (obs, reward, success) = jax.lax.scan(body, s0, actions)
        return jnp.concatenate([s0.obs[None], obs]), reward, success

    return jax.jit(jax.vmap(episode), compiler_options=compiler_options(env))


def errors(ours: dict, ref: dict, dist: np.ndarray) -> dict:
    """Max |ours - ref| of the obs (by slot group), the reward; success mismatches away from the radius (the
    fingers more than 2 mm from it, by the reference's distance), and all mismatches."""
    d = np.abs(np.asarray(ours["obs"], np.float64) - ref["obs"])
    mismatch = np.asarray(ours["success"]) != ref["success"]
    return dict(obs=float(d.max()), hand=float(d[..., :3].max()), object=float(d[..., 4:11].max()),
                reward=float(np.abs(np.asarray(ours["reward"], np.float64) - ref["reward"]).max()),
                success_mismatch=int(mismatch.sum()),
                success_mismatch_clear=int((mismatch & (np.abs(dist - 0.05) > 2e-3)).sum()),
                successes=int(np.asarray(ref["success"]).sum()))


def parity(name: str, with_metaworld: bool, env=None, rollout=None) -> dict:
    """Our env (this process's precision, its default solver options) against native MuJoCo on its model; with
    `with_metaworld`, also the env on the MJCF's own options (Meta-World's: 50 and 50) against native Meta-World,
    so that the comparison measures the implementation, not the lowered iterations."""
    env = make_env(name) if env is None else env
    rollout = make_rollout(env) if rollout is None else rollout
    tasks, rand_vecs, actions = fixed_episodes(env)

    def both(env, rollout):
        obs, reward, success = rollout(tasks, jnp.asarray(actions))
        ours = dict(obs=np.asarray(obs), reward=np.asarray(reward), success=np.asarray(success))
        ref = [native_episode(env.mj_model, rv, a) for rv, a in zip(rand_vecs, actions)]
        return ours, {k: np.stack([r[k] for r in ref]) for k in ref[0]}

    ours, ref = both(env, rollout)
    out = dict(dtype=str(ours["obs"].dtype), native=errors(ours, ref, ref["dist"]),
               goal_slots=float(np.abs(ours["obs"][..., 36:]).max()), max_contacts=int(ref["contacts"].max()),
               solver=[int(env.mj_model.opt.iterations), int(env.mj_model.opt.ls_iterations)])
    if with_metaworld:
        xml_env = type(env)(solver=XML_SOLVER)
        ours, ref = both(xml_env, make_rollout(xml_env))
        mw = native_metaworld(name, rand_vecs, actions)
        out["native_xml"] = errors(ours, ref, ref["dist"])
        out["metaworld"] = errors(ours, mw, ref["dist"])
        out["metaworld_vs_native"] = errors(ref, mw, ref["dist"])
        out["versions"] = str(mw["versions"])
    return out


# ---- the background workers: x64 parity, and one CLI training epoch ------------------------------------------
def _x64_main(names):
    jax.config.update("jax_enable_x64", True)
    for name in names:
        print(json.dumps({name: parity(name, os.path.exists(METAWORLD_PYTHON))}), flush=True)


@pytest.fixture(scope="module", autouse=True)
def workers(request, tmp_path_factory):
    """Start the x64 parity worker and the CLI epoch when the module begins, if their tests were selected."""
    names = {item.name.split("[")[0] for item in request.session.items if item.module.__name__.endswith(
        "test_metaworld")}
    from tests.conftest import start_worker, stop_workers  # not at the top: this file also runs as the worker

    procs = {}
    if "test_parity_x64" in names:
        procs["x64"] = start_worker(os.path.abspath(__file__), ["reach", "reach-wall"])
    if "test_cli_trains_one_tiny_epoch" in names:
        out = tmp_path_factory.mktemp("reach-cli") / "run"
        # the smallest schedule that still has every phase: one draw, one test task, one exploration episode
        args = ["-m", "experiments.train", "--env", CLI_ENV, "--algo", "globex", "--preset", "tiny",
                "--seeds", "0", "--epochs", "1", "--out", str(out), "--quiet", "--no-compile-cache"] + sum(
            (["--set", s] for s in ("num_train_tasks=2", "num_test_tasks=1", "exploration_episodes=1",
                                    "tasks_per_epoch=1", "grad_steps_per_epoch=1")), [])
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
        err = tempfile.TemporaryFile(mode="w+")
        procs["cli"] = subprocess.Popen([sys.executable, *args], cwd=root, env=env, stdout=subprocess.PIPE,
                                        stderr=err, text=True)
        procs["cli"].err_file, procs["cli"].out_dir = err, out
    yield procs
    stop_workers(list(procs.values()))


@pytest.fixture(scope="module")
def x64_results(workers):
    from tests.conftest import worker_results

    return worker_results(workers["x64"], timeout=1200)


# ---- fast: sizes, presets, tasks ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_sizes_dt_and_flags(name):
    from envs.registry import env_class

    cls = env_class(name)
    assert (cls.obs_size, cls.action_size, cls.episode_length) == (39, 4, 150)
    assert cls.has_success and not cls.can_terminate and not cls.fixed_tasks
    assert cls.sparse == name.endswith("-sparse")
    # Meta-World's hand box and observation bounds, written out above, are the ones the env and
    # envs.metaworld.native_episode use
    from envs.metaworld import HAND_SPACE

    np.testing.assert_array_equal(np.r_[cls.hand_low], HAND_LOW)
    np.testing.assert_array_equal(np.r_[cls.hand_high], HAND_HIGH)
    np.testing.assert_array_equal(np.r_[HAND_SPACE[0], -1.0], OBS_LO)
    np.testing.assert_array_equal(np.r_[HAND_SPACE[1], 1.0], OBS_HI)


def test_model_timestep_frames_and_changes(envs):
    for name in ("reach", "reach-wall"):
        env = envs[name]
        m = env.mj_model
        assert env.timestep == pytest.approx(0.0025) and env.n_frames == 5 and env.dt == pytest.approx(0.0125)
        # the MJCF's solver (Newton, 50 and 50, tolerance 1e-10, elliptic cones); the env's default lowers the
        # iterations only (tests/test_envs_mjx.py checks the rest of MjOption)
        ref = type(env).load_model(XML_SOLVER).opt
        assert (ref.iterations, ref.ls_iterations, ref.tolerance) == (50, 50, 1e-10)
        assert (m.opt.iterations, m.opt.ls_iterations) == (8, 8)
        assert (m.opt.tolerance, int(m.opt.cone)) == (1e-10, int(mujoco.mjtCone.mjCONE_ELLIPTIC))
        obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
        assert int(m.geom_type[obj]) == int(mujoco.mjtGeom.mjGEOM_MESH)
        mesh = int(m.geom_dataid[obj])
        assert m.mesh_vertnum[mesh] == 32  # a 16-sided prism
        grip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MESH, "eGripperBase")
        assert m.mesh_graph[m.mesh_graphadr[grip]] <= 32  # the hull's vertex count
        weld = [i for i in range(m.neq) if int(m.eq_type[i]) == int(mujoco.mjtEq.mjEQ_WELD)]
        assert len(weld) == 1 and np.allclose(m.eq_data[weld[0], 3:11], [0, 0, 0, -1, 0, 0, 0, 5])
        assert m.npair == 4 and np.all(m.pair_margin == 0)


def test_mjx_needs_the_changes():
    """MJX refuses the unmodified MJCF (its cylinder meets boxes) and takes the env's model."""
    from mujoco import mjx

    from envs.metaworld import ASSETS, sawyer_model

    plain = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, "sawyer_xyz", "sawyer_reach_v3.xml"))
    with pytest.raises(NotImplementedError, match="CYLINDER"):
        mjx.put_model(plain, impl="jax")
    mjx.put_model(sawyer_model("sawyer_reach_v3.xml"), impl="jax")


def test_explicit_pairs_keep_mujocos_mixed_contact_parameters(envs):
    """The object-finger pairs carry the parameters MuJoCo's dynamic contacts would have had (minus the margin):
    a pad pressed against the unmodified cylinder gives the same friction, solref and solimp natively."""
    from envs.metaworld import ASSETS

    m = envs["reach"].mj_model
    plain = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, "sawyer_xyz", "sawyer_reach_v3.xml"))
    d = mujoco.MjData(plain)
    g_obj = mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
    for p in range(m.npair):
        finger = ({int(m.pair_geom1[p]), int(m.pair_geom2[p])} - {g_obj}).pop()
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, finger)
        mujoco.mj_resetData(plain, d)
        mujoco.mj_forward(plain, d)
        # move the object onto the finger geom, so that the two collide
        d.qpos[9:12] = d.geom_xpos[mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_GEOM, name)]
        mujoco.mj_forward(plain, d)
        hits = [c for c in d.contact[: d.ncon] if {int(c.geom1), int(c.geom2)} == {g_obj, mujoco.mj_name2id(
            plain, mujoco.mjtObj.mjOBJ_GEOM, name)}]
        assert hits, name
        c = hits[0]
        assert c.dim == m.pair_dim[p]
        np.testing.assert_allclose(c.friction, m.pair_friction[p], err_msg=name)
        np.testing.assert_allclose(c.solref, m.pair_solref[p], err_msg=name)
        np.testing.assert_allclose(c.solimp, m.pair_solimp[p], err_msg=name)
        assert c.includemargin == pytest.approx(0.001)  # the margin the pair drops (MJX has none on meshes)


def test_settled_arm_holds_the_hand_at_its_start(envs):
    for env in (envs["reach"], envs["reach-wall"]):
        d = mujoco.MjData(env.mj_model)
        for k, v in env.settled.items():
            getattr(d, k)[:] = v
        mujoco.mj_forward(env.mj_model, d)
        np.testing.assert_allclose(d.mocap_pos[0], HAND_INIT)
        assert np.linalg.norm(d.xpos[env.hand_id] - HAND_INIT) < 0.01


def test_presets_follow_metacure(envs):
    from globex_jax.config import make_config, validate

    for name in NAMES:
        env = envs[name]
        paper = make_config(name, "globex", "paper", episode_length=150)
        assert (paper.num_train_tasks, paper.num_test_tasks, paper.latent_dim) == (50, 10, 4)
        assert (paper.grad_steps_per_epoch, paper.exploration_episodes, paper.reward_scale) == (1500, 3, 1.0)
        assert (paper.batch_size, paper.context_batch, paper.meta_batch) == (64, 64, 16)
        mc = make_config(name, "metacure", "paper", episode_length=150)
        assert (mc.encoder, mc.oracle, mc.consider_dynamics, mc.kl_lambda) == ("lstm", "one_hot", True, 0.1)
        assert (mc.initial_steps, mc.prior_steps, mc.posterior_steps, mc.extra_rl_steps) == (0, 300, 300, 300)
        assert (mc.belief_every, mc.belief_every_eval, mc.explore_init_meta_episodes) == (15, 15, 2)
        for algo in ("globex", "pearl", "metacure", "globex-metacure"):
            for preset in ("paper", "cpu", "tiny"):
                validate(make_config(name, algo, preset, episode_length=150), env)


@pytest.mark.parametrize("name", ["reach", "reach-wall"])
def test_goal_sampling(envs, name):
    env = envs[name]
    train, test = env.task_banks(jax.random.PRNGKey(3), 50, 10)
    assert train.goal.shape == (50, 3) and test.goal.shape == (10, 3) and test.obj_init.shape == (10, 3)
    for bank in (train, test):
        goal, obj = np.asarray(bank.goal), np.asarray(bank.obj_init)
        (g_lo, g_hi), (o_lo, o_hi) = (np.asarray(b, goal.dtype) for b in GOALS[name]), (
            np.asarray(b, obj.dtype) for b in OBJS[name])  # the bounds in the bank's precision
        assert np.all(goal >= g_lo) and np.all(goal <= g_hi)
        assert np.all(obj >= o_lo) and np.all(obj <= o_hi)
        assert np.all(np.linalg.norm(goal[:, :2] - obj[:, :2], axis=1) >= 0.15)  # ML1's resampling rule
        assert len(np.unique(goal, axis=0)) == len(goal)
    common = {tuple(g) for g in np.asarray(train.goal)} & {tuple(g) for g in np.asarray(test.goal)}
    assert not common, "train and test goals must be disjoint"
    again = env.task_banks(jax.random.PRNGKey(3), 50, 10)
    np.testing.assert_array_equal(np.asarray(again[0].goal), np.asarray(train.goal))


def test_reach_rejects_close_object_goal_pairs(envs):
    """reach's ranges let the object come within 0.15 of the goal: those draws are replaced, not kept."""
    env = envs["reach"]
    bank = env.sample_tasks(jax.random.PRNGKey(0), 2000)
    dist = np.linalg.norm(np.asarray(bank.goal)[:, :2] - np.asarray(bank.obj_init)[:, :2], axis=1)
    assert dist.min() >= 0.15 and dist.min() < 0.16  # the cut is active, and the draws go up to it


# ---- fast: reward, success, observation pieces -----------------------------------------------------------------
class Positions(NamedTuple):
    """The one Data field the reward reads: the two finger sites at the rows the env indexes."""

    site_xpos: jax.Array


def _at_distance(env, goal, dist):
    """Positions whose fingers' centre is `dist` from `goal` along x."""
    sites = np.zeros((env.mj_model.nsite, 3))
    centre = np.asarray(goal) + np.array([dist, 0.0, 0.0])
    sites[env.finger_sites[0]] = centre + [0, 0.01, 0]
    sites[env.finger_sites[1]] = centre - [0, 0.01, 0]
    return Positions(jnp.asarray(sites))


def test_reward_and_success_hand_computed(envs):
    from envs.metaworld import ReachTask

    env = envs["reach"]
    goal = np.array([0.0, 0.9, 0.2])
    task = ReachTask(goal=jnp.asarray(goal), obj_init=jnp.zeros(3))
    margin = np.linalg.norm(HAND_INIT - goal)  # 0.3: ||hand_init - goal||
    # (distance, reward, success): inside the radius 10; at radius + margin the long tail's 0.1; at radius +
    # margin / 3 the tail's 1 / (1 + 1) = 0.5
    cases = [(0.0, 10.0, True), (0.0499, 10.0, True), (0.05 + margin, 1.0, False),
             (0.05 + margin / 3, 5.0, False), (0.05 + 2 * margin, 10.0 / 37, False)]
    for dist, reward, success in cases:
        r, s = env.reward_and_success(_at_distance(env, goal, dist), task)
        assert float(r) == pytest.approx(reward, rel=1e-5) and bool(s) == success, dist
        sparse = envs["reach-sparse"].reward(r, s)
        assert float(sparse) == pytest.approx(reward if success else 0.0, abs=1e-6), dist
        assert float(env.reward(r, s)) == pytest.approx(reward, rel=1e-5)


def test_quaternion_matches_scipy():
    from scipy.spatial.transform import Rotation

    from envs.metaworld import quat_from_matrix

    rots = Rotation.random(64, random_state=0)
    # each of scipy's four branches (largest of the diagonal and the trace): near-identity and half turns
    extra = Rotation.from_rotvec([[0, 0, 0.1], [np.pi * 0.99, 0, 0], [0, np.pi * 0.99, 0], [0, 0, np.pi * 0.99]])
    for r in list(rots) + list(extra):
        mat = r.as_matrix()
        # Meta-World's reading: from_matrix (its sign depends on the branch), not the stored quaternion
        np.testing.assert_allclose(np.asarray(quat_from_matrix(jnp.asarray(mat))),
                                   Rotation.from_matrix(mat).as_quat(), atol=1e-6)


def test_success_rate_is_the_final_flag_averaged_and_absent_without_one():
    from globex_jax.evaluate import summarize, summary_keys
    from globex_jax.rollout import final_flag

    flags = jnp.array([False, True, True, False])
    assert bool(final_flag(flags, jnp.ones(4))) is False  # the end of the episode, not any step
    assert bool(final_flag(flags, jnp.array([1.0, 1.0, 1.0, 0.0]))) is True  # the last valid step
    base = dict(adapt_return=jnp.array([1.0, 3.0]), explore_return=jnp.zeros((2, 3)))
    assert "success_rate" not in summarize(base)
    out = summarize(dict(base, adapt_success=jnp.array([True, False])))
    assert float(out["success_rate"]) == 0.5
    assert "success_rate_chain" in summarize(dict(base, adapt_success=jnp.array([True, True])), "_chain")
    assert summary_keys(make_env("point-robot")) == ("adapt_return", "adapt_return_std", "explore_return")
    assert "success_rate" in summary_keys(make_env("reach"))


def test_env_table_lists_both_tasks():
    readme = open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "envs",
                               "README.md")).read()
    for name in NAMES:
        assert f"| `{name}` |" in readme, name


# ---- slow: float32 rollouts, parity and the unobserved goal ---------------------------------------------------
@pytest.fixture(scope="module")
def reach_rollout(envs):
    """The float32 rollout of reach, compiled once for every slow test of this process."""
    return make_rollout(envs["reach"])


@pytest.fixture(scope="module")
def float32_parity(envs, reach_rollout):
    return parity("reach", os.path.exists(METAWORLD_PYTHON), envs["reach"], reach_rollout)


@slow
def test_goal_slots_are_zero_and_the_goal_is_unobserved(envs, reach_rollout):
    """ML1 zeroes the goal's slots: two tasks that differ only in the goal observe the same episode."""
    tasks, _, actions = fixed_episodes(envs["reach"])
    same_obj = tasks.replace(obj_init=jnp.broadcast_to(tasks.obj_init[0], tasks.obj_init.shape))
    actions = np.broadcast_to(actions[0], actions.shape)
    obs, reward, _ = reach_rollout(same_obj, jnp.asarray(actions))
    obs, reward = np.asarray(obs), np.asarray(reward)
    assert np.all(obs[..., 36:] == 0)
    np.testing.assert_array_equal(obs[0], obs[1])
    assert np.abs(reward[0] - reward[1]).max() > 0.1  # the goals differ: the rewards do


@slow
def test_parity_float32(float32_parity):
    r = float32_parity
    print("reach float32", json.dumps(r))
    assert r["dtype"] == "float32" and r["goal_slots"] == 0.0
    assert r["max_contacts"] <= 16, r  # within MAX_CONTACT_POINTS, where MJX's cap is exact
    n = r["native"]
    assert n["successes"] > 0, "no step reached the goal: success went unchecked"
    assert n["obs"] < 2e-3 and n["reward"] < 0.1 and n["success_mismatch_clear"] == 0, n


@slow
def test_parity_float32_native_metaworld(float32_parity):
    if "metaworld" not in float32_parity:
        pytest.skip(NO_METAWORLD)
    r = float32_parity["metaworld"]
    assert r["obs"] < 3e-3 and r["reward"] < 0.1 and r["success_mismatch_clear"] == 0, float32_parity


@slow
@pytest.mark.parametrize("name", ["reach", "reach-wall"])
def test_parity_x64(x64_results, name):
    r = x64_results[name]
    print(name, "x64", json.dumps(r))
    assert r["dtype"] == "float64" and r["goal_slots"] == 0.0
    assert r.get("max_contacts", 0) <= 16, r  # within MAX_CONTACT_POINTS, where MJX's cap is exact
    n = r["native"]
    # MJX and MuJoCo 4.0.1 differ in the weld's reference acceleration, and on reach-wall in where their convex
    # collisions put the contacts with the wall (envs/README.md, "MetaWorld")
    assert n["obs"] < (1e-3 if name == "reach" else 5e-3) and n["reward"] < 0.2, r
    assert n["success_mismatch_clear"] == 0, r
    if name == "reach":
        assert n["successes"] > 0, "no step reached the goal: success went unchecked"
    if "metaworld" not in r:
        pytest.skip(NO_METAWORLD)
    assert r["metaworld"]["obs"] < 3e-3 and r["metaworld"]["success_mismatch_clear"] == 0, r


# ---- slow: training through the CLI ---------------------------------------------------------------------------
@slow
def test_cli_trains_one_tiny_epoch(workers):
    proc = workers["cli"]
    _, _ = proc.communicate(timeout=1200)
    proc.err_file.seek(0)
    assert proc.returncode == 0, proc.err_file.read()[-4000:]
    rows = [json.loads(line) for line in open(proc.out_dir / "metrics.jsonl")]
    assert len(rows) == 1 and 0.0 <= rows[0]["success_rate"] <= 1.0
    assert np.isfinite(rows[0]["adapt_return"]) and rows[0]["adapt_return"] >= 0.0  # sparse: never negative


if __name__ == "__main__":
    _x64_main(sys.argv[1:])
