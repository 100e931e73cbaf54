"""Solver options against the reference physics (SPEC section 5, "Physics is the task"; issue 23, item 6).

    python -m experiments.physics [--robots cheetah,ant,humanoid,hopper,walker] [--episodes 64]
        [--settings LIST] [--policy RUN_DIR] [--mjx LIST] [--out FILE.json]

The reference physics is each MJCF's own <option> with MuJoCo's defaults, Euler damping on
(`envs.mjx_base.XML_SOLVER`: nothing overridden). Every candidate keeps the reference's solver
(Newton) and Euler damping and lowers only `iterations` and `ls_iterations`.

Per robot and setting, `--episodes` fixed episodes of H steps are stepped with native MuJoCo
(`mujoco.mj_step`, float64): episode i starts from the env's own reset noise (`env.init_state`
with key fold_in(PRNGKey(seed), i)), plays uniform random actions in [-1, 1] from a fixed
generator, and, for tasks that change the physics (rand-params), runs on task i of one fixed
task sample. Every setting sees the same starts, actions and tasks. Rewards and terminations are
the env classes' own (`env._reward_and_done`, vmapped over the recorded states); an episode ends
at its first termination. The cheetah's three tasks share one set of trajectories (the physics
does not depend on their task); cheetah-vel-sparse scores its first 64 steps.

Compared with the reference, per env:
- the mean episode return: a setting passes when |mean - mean_ref| <= 2 s.e. of the reference's;
- the forward velocity of every step that counts (before termination), pooled over episodes:
  scipy.stats.ks_2samp against the reference's; passes at p > 0.05. The per-episode mean velocity's
  KS p (64 independent samples) is reported beside it.
The yardstick is the reference itself with its initial qpos and qvel moved by 1e-7 U(-1, 1) per
element (`ref+1e-7`): the spread the chaos of these systems already causes.

Forward velocity: Δqpos[0] / dt (cheetah, hopper, walker: the root slide), Δ torso xpos_x / dt
(ant), Δ centre-of-mass x / dt (humanoid; the same mass-weighted xipos as its reward).

`--policy RUN_DIR` (cheetah-vel only) adds the episodes of that run's latest checkpoint: the
policy acts in JAX (the trainer's own `Agent`: deterministic action tanh(mean), z_g drawn once per
episode from the prior N(0, I), z_l from the local encoder on the last transition, sampled as in
training), and the physics steps in native MuJoCo, one control step at a time for all episodes.

The Sawyer arm (`sawyer-reach`, `sawyer-reach-wall`: reach and reach-wall; the -sparse envs share their
physics) has no forward velocity and never terminates. Its episodes are Meta-World's reset and mocap control
(`envs.metaworld.native_episode`) on the env's tasks: even episodes head for the goal for 40 steps and then
dither (as the parity tests' fixed episodes), odd ones play uniform random actions. The return is the dense
reward's; the per-step statistic in place of the velocity is the fingers' distance to the goal (the quantity
the reward reads), pooled over steps for the KS test and averaged per episode; the rows add the final success
rate and how far the hand strays from the reference's hand (max over steps, mean and max over episodes). The
perturbed reference moves the state after the reset by 1e-7 U(-1, 1) per element.

`--niter [--batch B] [--steps H] [--actions uniform,bangbang,zero,sine] [--settings default;I,L]` counts, in
MJX, the Newton iterations each physics step takes, per episode and as the vmapped batch's maximum (MJX's
solver loop runs until every episode of the batch has converged or reached `iterations`, so the batch pays its
maximum), over H control steps from the env's reset, and times the same program under each action pattern.

`--mjx LIST` reruns the random-action episodes of the listed settings in MJX (the env itself,
float32, `env.reset_to` + `env.step` in a vmapped scan) and compares them with the native
reference the same way: the statistics of the engine that trains, not only of MuJoCo.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import sys
import time

import numpy as np

# robot -> its envs; the first one's tasks drive the physics (only rand-params tasks change it)
ROBOTS = {
    "cheetah": ("cheetah-vel", "cheetah-dir", "cheetah-vel-sparse"),
    "ant": ("ant-dir",),
    "humanoid": ("humanoid-dir",),
    "hopper": ("hopper-rand-params",),
    "walker": ("walker-rand-params",),
    # the Sawyer arm (MetaWorld): its -sparse envs share the physics and the dense reward's distance
    "sawyer-reach": ("reach",),
    "sawyer-reach-wall": ("reach-wall",),
}
SAWYER = ("sawyer-reach", "sawyer-reach-wall")
PERTURBATION = 1e-7
PASS_SE, PASS_P = 2.0, 0.05
SNAP_FIELDS = ("qpos", "qvel", "xpos", "xipos", "ctrl", "cfrc_ext")
INSTABILITY = ("mjWARN_BADQACC", "mjWARN_BADQVEL", "mjWARN_BADQPOS")


# ---- settings ------------------------------------------------------------------------------------
def parse_setting(text: str):
    """'ref' (the MJCF's options), 'ref+1e-7[#J]' (the same from a perturbed start, draw J), 'I,L'
    (iterations I, line-search iterations L, 'ref' for the MJCF's), or 'I,L,noeuler' (Euler damping
    off, for context: the old default). Returns (label, SolverOptions, perturbation draw or None)."""
    from envs.mjx_base import XML_SOLVER, SolverOptions

    if text == "ref":
        return text, XML_SOLVER, None
    if text.startswith("ref+1e-7"):  # ref+1e-7 or ref+1e-7#J: the J-th perturbation draw (0 by default)
        draw = text.partition("#")[2]
        return text, XML_SOLVER, int(draw) if draw else 0
    parts = text.split(",")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "noeuler"):
        raise ValueError(f"setting: expected ref, ref+1e-7, I,L or I,L,noeuler; got {text!r}")

    def value(p):
        return None if p == "ref" else int(p)

    eulerdamp = False if len(parts) == 3 else None  # None keeps the MJCF's: on
    opts = SolverOptions(solver=None, iterations=value(parts[0]), ls_iterations=value(parts[1]), eulerdamp=eulerdamp)
    return text, opts, None


def default_settings(ref_iterations: int, perturbations: int) -> list[str]:
    """ref, `perturbations` perturbed copies, then iterations 1, 2, 4, 8 and 16 where below the MJCF's, and the
    MJCF's, each with line-search iterations 4, 8 and the MJCF's, and the old default (1, 8, Euler damping off)
    for context."""
    its = [i for i in (1, 2, 4, 8, 16) if i < ref_iterations] + ["ref"]
    out = ["ref"] + [f"ref+1e-7#{j}" for j in range(perturbations)]
    for it in its:
        for ls in (4, 8, "ref"):
            if not (it == "ref" and ls == "ref"):
                out.append(f"{it},{ls}")
    return out + ["1,8,noeuler"]


def resolved(env_cls, opts) -> tuple[int, int, bool]:
    """(iterations, ls_iterations, eulerdamp) that `opts` gives on the robot's MJCF."""
    import mujoco

    m = env_cls.load_model(opts)
    damp = not (m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP))
    return int(m.opt.iterations), int(m.opt.ls_iterations), bool(damp)


# ---- episodes: starts, actions, tasks --------------------------------------------------------------
def episode_inputs(env, n: int, seed: int):
    """Fixed starts (the env's reset noise), random actions [n, H, nu] and a task sample of n tasks."""
    import jax


    key = jax.random.PRNGKey(seed)
    starts = [env.init_state(jax.random.fold_in(key, i)) for i in range(n)]
    qpos = np.stack([np.asarray(q, np.float64) for q, _ in starts])
    qvel = np.stack([np.asarray(v, np.float64) for _, v in starts])
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (n, env.episode_length, env.action_size))
    return qpos, qvel, actions, task_sample(env, n, seed)


def task_sample(env, n: int, seed: int):
    """n tasks: the fixed tasks in turn, or n sampled ones; the same for every setting."""
    import jax
    import jax.numpy as jnp

    from envs.base import take_task

    if env.fixed_tasks:
        bank = env.fixed_bank()
        return take_task(bank, jnp.arange(n) % jax.tree.leaves(bank)[0].shape[0])
    return env.sample_tasks(jax.random.fold_in(jax.random.PRNGKey(seed), 10_000), n)


def perturb(qpos, qvel, seed: int, draw: int):
    rng = np.random.default_rng([seed + 1, draw])
    return (qpos + PERTURBATION * rng.uniform(-1, 1, qpos.shape),
            qvel + PERTURBATION * rng.uniform(-1, 1, qvel.shape))


# ---- native MuJoCo --------------------------------------------------------------------------------
class NativeBatch:
    """Episodes stepped with mj_step, one MjData each, recording what the rewards and observations read.

    Mirrors `MjxEnv.reset_to` / `step`: free-joint quaternions normalised at the start (MJX's forward
    writes them back), `n_frames` steps per control step at a fixed ctrl, and for the humanoid
    mj_rnePostConstraint after the forward pass and after every control step (its cfrc_ext).
    """

    def __init__(self, env, models, qpos, qvel, horizon: int):
        import mujoco

        self.env, self.models, self.t = env, models, 0
        self.rne = env.name == "humanoid-dir"
        self.data = []
        E = len(models)
        m0 = models[0]
        shapes = dict(qpos=(m0.nq,), qvel=(m0.nv,), xpos=(m0.nbody, 3), xipos=(m0.nbody, 3), ctrl=(m0.nu,),
                      cfrc_ext=(m0.nbody, 6))
        self.out = {f: np.zeros((E, horizon + 1) + s) for f, s in shapes.items()}
        for e, m in enumerate(models):
            d = mujoco.MjData(m)
            d.qpos[:], d.qvel[:] = qpos[e], qvel[e]
            mujoco.mj_normalizeQuat(m, d.qpos)
            mujoco.mj_forward(m, d)
            if self.rne:
                mujoco.mj_rnePostConstraint(m, d)
            self.data.append(d)
            self._record(e, d)
        self._lo, self._hi = m0.actuator_ctrlrange.T.copy()

    def _record(self, e, d):
        for f in SNAP_FIELDS:
            self.out[f][e, self.t] = getattr(d, f)

    def step(self, actions):
        """One control step of every episode; actions [E, nu] in [-1, 1] (clipped, rescaled as `env.ctrl`)."""
        import mujoco

        self.t += 1
        ctrl = self._lo + 0.5 * (np.clip(actions, -1.0, 1.0) + 1.0) * (self._hi - self._lo)
        for e, (m, d) in enumerate(zip(self.models, self.data)):
            d.ctrl[:] = ctrl[e]
            for _ in range(self.env.n_frames):
                mujoco.mj_step(m, d)
            if self.rne:
                mujoco.mj_rnePostConstraint(m, d)
            self._record(e, d)

    def warnings(self) -> np.ndarray:
        """Per episode: how many times MuJoCo flagged an unstable state (it then resets the data)."""
        import mujoco

        ids = [int(getattr(mujoco.mjtWarning, w)) for w in INSTABILITY]
        return np.array([sum(int(d.warning[i].number) for i in ids) for d in self.data])


def host_models(env, opts, tasks, n: int):
    """The host model of each episode with `opts` applied: one shared model, or one per rand-params task."""
    from envs.base import take_task
    from envs.mjx_base import load_mj_model

    if not hasattr(env, "build_mj_model"):
        return [load_mj_model(env.xml, opts)] * n
    # an env on these options: its host models start from the MJCF with `opts` applied, then are scaled
    # and mj_setConst'd per task (applying `opts` to the env's own models would keep its defaults where
    # `opts` says "the MJCF's")
    env = type(env)(solver=opts)
    return [env.task_mj_model(take_task(tasks, i)) for i in range(n)]


def run_native(env, opts, qpos, qvel, actions, tasks):
    models = host_models(env, opts, tasks, len(qpos))
    batch = NativeBatch(env, models, qpos, qvel, actions.shape[1])
    for t in range(actions.shape[1]):
        batch.step(actions[:, t])
    return batch.out, batch.warnings()


# ---- MJX (the env itself) ---------------------------------------------------------------------------
def run_mjx(env_cls, opts, qpos, qvel, actions, tasks):
    """The same episodes through the env's own reset_to / step in MJX (float32), vmapped over episodes."""
    import jax
    import jax.numpy as jnp

    from envs.mjx_base import data_field

    env = env_cls(solver=opts)

    def episode(task, q, v, acts):
        s0 = env.reset_to(q, v, task)

        def body(s, a):
            s1 = env.step(s, a, task)
            return s1, s1.physics

        _, traj = jax.lax.scan(body, s0, acts)
        snap = lambda d: {f: data_field(d, f) for f in SNAP_FIELDS}  # noqa: E731
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), snap(s0.physics), snap(traj))

    fn = jax.jit(jax.vmap(episode))
    out = fn(tasks, jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32), jnp.asarray(actions, jnp.float32))
    out = {k: np.asarray(v, np.float64) for k, v in out.items()}
    return out, np.zeros(len(qpos), int)


# ---- rewards, velocities, statistics ------------------------------------------------------------------
def reward_fn(env):
    """jit(snaps, actions [E, T, nu], tasks) -> (reward, terminated) [E, T] from the env's own _reward_and_done."""
    import jax
    import jax.numpy as jnp
    from flax import struct

    @struct.dataclass
    class Snap:  # the mjx.Data fields the rewards read, with the same names
        qpos: jax.Array
        qvel: jax.Array
        xpos: jax.Array
        xipos: jax.Array
        ctrl: jax.Array
        cfrc_ext: jax.Array

    def one(snap, t, action, task):
        d0 = jax.tree.map(lambda x: x[t], snap)
        d1 = jax.tree.map(lambda x: x[t + 1], snap)
        r, done = env._reward_and_done(d0, d1, jnp.clip(action, -1.0, 1.0), task)
        return jnp.asarray(r, jnp.float32), jnp.asarray(done, bool)

    def per_episode(snap, actions, task):
        ts = jnp.arange(actions.shape[0])
        return jax.vmap(one, in_axes=(None, 0, 0, None))(snap, ts, actions, task)

    run = jax.jit(jax.vmap(per_episode))

    def call(snaps, actions, tasks):
        s = Snap(**{f: jnp.asarray(snaps[f], jnp.float32) for f in SNAP_FIELDS})
        r, d = run(s, jnp.asarray(actions, jnp.float32), tasks)
        return np.asarray(r, np.float64), np.asarray(d)

    return call


def forward_velocity(env, snaps) -> np.ndarray:
    """[E, T] forward velocity of each control step (see the module docstring)."""
    if env.name == "ant-dir":
        x = snaps["xpos"][:, :, env.torso_id, 0]
    elif env.name == "humanoid-dir":
        mass = np.asarray(env.mj_model.body_mass, np.float64)
        x = (snaps["xipos"][:, :, :, 0] * mass).sum(-1) / mass.sum()
    else:
        x = snaps["qpos"][:, :, 0]
    return np.diff(x, axis=1) / env.dt


def episode_stats(env, rewards, done, velocity, warnings) -> dict:
    """An episode runs up to its first termination (that step included) or H steps."""
    H = env.episode_length
    rewards, done, velocity = rewards[:, :H], done[:, :H], velocity[:, :H]
    ended_before = np.concatenate([np.zeros((len(done), 1), bool), np.cumsum(done, axis=1)[:, :-1] > 0], axis=1)
    valid = ~ended_before
    returns = np.where(valid, rewards, 0.0).sum(1)
    lengths = valid.sum(1)
    return dict(
        returns=returns,
        lengths=lengths,
        velocity=velocity[valid],
        episode_velocity=np.where(valid, velocity, 0.0).sum(1) / lengths,
        # the same episodes run on to H steps, terminations ignored: random actions end the hopper's
        # and the humanoid's episodes within a few dozen steps, long before a trained policy's would
        full_returns=rewards.sum(1),
        full_velocity=velocity.ravel(),
        unstable_episodes=int((warnings > 0).sum()),
    )


def compare(stats: dict, ref: dict) -> dict:
    from scipy.stats import ks_2samp

    n = len(stats["returns"])
    se = float(np.std(stats["returns"], ddof=1) / np.sqrt(n))
    ref_se = float(np.std(ref["returns"], ddof=1) / np.sqrt(len(ref["returns"])))
    diff = float(np.mean(stats["returns"]) - np.mean(ref["returns"]))
    ks = ks_2samp(stats["velocity"], ref["velocity"])
    ks_ep = ks_2samp(stats["episode_velocity"], ref["episode_velocity"])
    full_se = float(np.std(ref["full_returns"], ddof=1) / np.sqrt(len(ref["full_returns"])))
    full_diff = float(np.mean(stats["full_returns"]) - np.mean(ref["full_returns"]))
    full_ks = ks_2samp(stats["full_velocity"], ref["full_velocity"])
    full_passed = abs(full_diff) <= PASS_SE * full_se and full_ks.pvalue > PASS_P
    return dict(
        mean_return=float(np.mean(stats["returns"])),
        se=se,
        diff=diff,
        diff_in_ref_se=diff / ref_se,
        ks_d=float(ks.statistic),
        ks_p=float(ks.pvalue),
        ks_episode_p=float(ks_ep.pvalue),
        mean_velocity=float(np.mean(stats["velocity"])),
        mean_length=float(np.mean(stats["lengths"])),
        unstable_episodes=stats["unstable_episodes"],
        passed=bool(abs(diff) <= PASS_SE * ref_se and ks.pvalue > PASS_P),
        full_mean_return=float(np.mean(stats["full_returns"])),
        full_diff_in_ref_se=full_diff / full_se,
        full_ks_p=float(full_ks.pvalue),
        full_passed=bool(full_passed),
    )


# ---- trained policy (cheetah-vel) ----------------------------------------------------------------------
def load_policy(run_dir: str):
    """(config, agent, params of run 0, epoch) from RUN_DIR's latest checkpoint."""
    import jax

    from experiments.checkpointed import restore_run

    exp, states, meta = restore_run(run_dir)
    cfg = exp.cfg
    params = jax.tree.map(lambda x: x[0], states.params)
    return cfg, exp.trainer.agent, params, int(meta["epoch"])


def policy_runner(env, agent, params, n: int, seed: int):
    """run(models, qpos, qvel, tasks) -> (snaps, actions): the policy in JAX, the physics in native MuJoCo."""
    import jax
    import jax.numpy as jnp

    from globex_jax.replay import context_vector

    H, L = env.episode_length, agent.L
    key = jax.random.PRNGKey(seed + 2)
    k_zg, k_zl0, k_steps = jax.random.split(key, 3)
    # z_g: one draw from the prior N(0, I) per episode, the same in every setting
    zg = jax.vmap(lambda k: agent.global_input(k, jnp.zeros(L), jnp.ones(L)))(jax.random.split(k_zg, n))
    zl0 = jax.vmap(lambda k: agent.local_initial(params, k))(jax.random.split(k_zl0, n))
    step_keys = jax.random.split(k_steps, H * n * 2).reshape(H, n, 2, -1)

    def fields(s):
        return {f: jnp.asarray(s[f], jnp.float32) for f in SNAP_FIELDS}

    class D:  # attribute view of one episode's recorded fields for env._obs / _reward_and_done
        def __init__(self, d):
            self.__dict__.update(d)

    def obs_one(d, task):
        return env._obs(D(d), task)

    def act(obs, zl):
        return jax.vmap(lambda o, g, l: agent.act(params, None, o, g, l, True))(obs, zg, zl)

    def after(d0, d1, obs, action, task, keys):
        """reward, done, next obs, next z_l, next action of every episode after one native control step."""
        def reward_done(a, b, u, t):
            r, done = env._reward_and_done(D(a), D(b), u, t)
            return jnp.asarray(r, jnp.float32), jnp.asarray(done, bool)

        r, done = jax.vmap(reward_done)(d0, d1, action, task)
        nxt = jax.vmap(obs_one)(d1, task)
        ctx = context_vector(obs, action, r, nxt, agent.use_next_obs)
        zl = jax.vmap(lambda k, c: agent.local_from_context(params, k, c))(keys[:, 0], ctx)
        return r, done, nxt, zl, act(nxt, zl)

    after = jax.jit(after)
    first = jax.jit(lambda d, task: (lambda o: (o, act(o, zl0)))(jax.vmap(obs_one)(d, task)))

    def run(models, qpos, qvel, tasks):
        batch = NativeBatch(env, models, qpos, qvel, H)
        snap = lambda t: fields({f: batch.out[f][:, t] for f in SNAP_FIELDS})  # noqa: E731
        obs, action = first(snap(0), tasks)
        actions = np.zeros((n, H, env.action_size))
        for t in range(H):
            a = np.asarray(action, np.float64)
            actions[:, t] = a
            batch.step(a)
            _, _, obs, _, action = after(snap(t), snap(t + 1), obs, action, tasks, step_keys[t])
        return batch.out, actions, batch.warnings()

    return run


# ---- the Sawyer arm (MetaWorld) --------------------------------------------------------------------------
def sawyer_inputs(env, n: int, seed: int):
    """n tasks, their rand_vecs [n, 6] and actions [n, H, 4]: even episodes head for the goal for 40 steps
    (noisy) and then dither, odd ones are uniform random."""
    import jax

    from envs.metaworld import HAND_INIT

    tasks = env.sample_tasks(jax.random.fold_in(jax.random.PRNGKey(seed), 10_000), n)
    goal = np.asarray(tasks.goal, np.float64)
    rng = np.random.default_rng(seed)
    H = env.episode_length
    actions = rng.uniform(-1.0, 1.0, (n, H, env.action_size))
    for i in range(0, n, 2):
        v = (goal[i] - np.asarray(HAND_INIT)) / (env.action_scale * 40)
        actions[i, :40, :3] = np.clip(v + rng.uniform(-0.2, 0.2, (40, 3)), -1, 1)
        actions[i, 40:, :3] = rng.uniform(-0.1, 0.1, (H - 40, 3))
    rand_vecs = np.concatenate([np.asarray(tasks.obj_init, np.float64), goal], 1)
    return tasks, rand_vecs, actions


def sawyer_native(env, opts, rand_vecs, actions, seed: int, draw):
    from envs.metaworld import native_episode

    m = type(env).load_model(opts)
    out = []
    for e, (rv, acts) in enumerate(zip(rand_vecs, actions)):
        noise = None
        if draw is not None:
            rng = np.random.default_rng([seed + 1, draw, e])
            noise = (PERTURBATION * rng.uniform(-1, 1, m.nq), PERTURBATION * rng.uniform(-1, 1, m.nv))
        out.append(native_episode(m, rv, acts, env.n_frames, noise))
    return {k: np.stack([o[k] for o in out]) for k in ("obs", "reward", "success", "dist", "unstable")}


def sawyer_mjx(env_cls, opts, tasks, actions):
    """The same episodes through the env itself in MJX (float32): reset, then env.step in a vmapped scan."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from envs.base import compiler_options

    env = env_cls(solver=opts)

    def episode(task, acts):
        s0 = env.reset(jax.random.PRNGKey(0), task)

        def body(s, a):
            s1 = env.step(s, a, task)
            # the positions after the step, as env.step reads them for its reward
            now = mjx.kinematics(env.task_model(task), s1.physics)
            d = jnp.linalg.norm(env.tcp_center(now) - task.goal)
            return s1, (s1.obs, s1.reward, s1.info["success"], d)

        _, (obs, reward, success, dist) = jax.lax.scan(body, s0, acts)
        return jnp.concatenate([s0.obs[None], obs]), reward, success, dist

    fn = jax.jit(jax.vmap(episode), compiler_options=compiler_options(env))
    obs, reward, success, dist = (np.asarray(x, np.float64) for x in fn(tasks, jnp.asarray(actions, jnp.float32)))
    return dict(obs=obs, reward=reward, success=success > 0.5, dist=dist, unstable=np.zeros(len(obs), int))


def sawyer_stats(ep: dict) -> dict:
    """episode_stats' fields for the arm: the distance to the goal stands in for the velocity."""
    returns = ep["reward"].sum(1)
    dist = ep["dist"]
    return dict(returns=returns, lengths=np.full(len(returns), dist.shape[1]), velocity=dist.ravel(),
                episode_velocity=dist.mean(1), full_returns=returns, full_velocity=dist.ravel(),
                unstable_episodes=int((np.asarray(ep["unstable"]) > 0).sum()),
                success=ep["success"][:, -1], hand=ep["obs"][:, :, :3])


def sawyer_rows(robot, settings, n, seed, mjx_settings, log):
    from envs.registry import env_class, make_env

    name = ROBOTS[robot][0]
    env = make_env(name)
    moved = [t for t in mjx_settings if parse_setting(t)[2] is not None]
    if moved:
        raise ValueError(f"--mjx: {moved[0]!r}: the Sawyer's MJX rows run from the env's own reset, unperturbed")
    tasks, rand_vecs, actions = sawyer_inputs(env, n, seed)
    results, ref, mjx_ref = [], None, None
    for engine, group in (("native", settings), ("mjx", mjx_settings)):
        for text in group:
            label, opts, perturbed = parse_setting(text)
            t0 = time.perf_counter()
            if engine == "native":
                ep = sawyer_native(env, opts, rand_vecs, actions, seed, perturbed)
            else:
                ep = sawyer_mjx(env_class(name), opts, tasks, actions)
            stats = sawyer_stats(ep)
            wall = time.perf_counter() - t0
            if engine == "native" and label == "ref":
                ref = stats
            its, ls, damp = resolved(env_class(name), opts)
            baselines = [(engine, ref)] + ([("mjx vs mjx ref", mjx_ref)] if engine == "mjx" and mjx_ref else [])
            for kind, base in baselines:
                stray = np.abs(stats["hand"] - base["hand"]).max(axis=(1, 2))
                row = dict(robot=robot, env=name, engine=kind, setting=label, iterations=its, ls_iterations=ls,
                           eulerdamp=damp, perturbed=perturbed is not None, episodes=n, wall_s=round(wall, 2),
                           **compare(stats, base), success_rate=float(stats["success"].mean()),
                           ref_success_rate=float(base["success"].mean()),
                           hand_stray_mean=float(stray.mean()), hand_stray_max=float(stray.max()))
                results.append(row)
                log(row)
            if engine == "mjx" and label == "ref":
                mjx_ref = stats
    return results


# ---- the driver ---------------------------------------------------------------------------------
def robot_rows(robot, settings, n, seed, mjx_settings, log):
    from envs.registry import env_class, make_env

    if robot in SAWYER:
        return sawyer_rows(robot, settings, n, seed, mjx_settings, log)
    names = ROBOTS[robot]
    envs = {name: make_env(name) for name in names}
    lead = envs[names[0]]
    qpos, qvel, actions, lead_tasks = episode_inputs(lead, n, seed)
    tasks = {name: lead_tasks if name == names[0] else task_sample(envs[name], n, seed) for name in names}
    rewards = {name: reward_fn(env) for name, env in envs.items()}

    def evaluate(snaps, warnings, acts):
        out = {}
        for name, env in envs.items():
            r, d = rewards[name](snaps, acts, tasks[name])
            out[name] = episode_stats(env, r, d, forward_velocity(env, snaps), warnings)
        return out

    results, ref, mjx_ref = [], None, None
    for engine, group in (("native", settings), ("mjx", mjx_settings)):
        for text in group:
            label, opts, perturbed = parse_setting(text)
            q, v = (qpos, qvel) if perturbed is None else perturb(qpos, qvel, seed, perturbed)
            t0 = time.perf_counter()
            if engine == "native":
                snaps, warnings = run_native(lead, opts, q, v, actions, lead_tasks)
            else:
                snaps, warnings = run_mjx(env_class(names[0]), opts, q, v, actions, lead_tasks)
            stats = evaluate(snaps, warnings, actions)
            wall = time.perf_counter() - t0
            if engine == "native" and label == "ref":
                ref = stats
            its, ls, damp = resolved(type(lead), opts)
            # every row against the native reference; MJX rows also against MJX's own reference when it ran
            # first in --mjx: float32 and MJX's engine differ from native float64 by themselves
            baselines = [(engine, ref)] + ([("mjx vs mjx ref", mjx_ref)] if engine == "mjx" and mjx_ref else [])
            for name in names:
                for kind, base in baselines:
                    row = dict(robot=robot, env=name, engine=kind, setting=label, iterations=its,
                               ls_iterations=ls, eulerdamp=damp, perturbed=perturbed is not None, episodes=n,
                               wall_s=round(wall, 2), **compare(stats[name], base[name]))
                    results.append(row)
                    log(row)
            if engine == "mjx" and label == "ref":
                mjx_ref = stats
    return results


def policy_rows(run_dir, settings, n, seed, log):
    from envs.registry import make_env

    env = make_env("cheetah-vel")
    cfg, agent, params, epoch = load_policy(run_dir)
    if cfg.env != env.name:
        raise ValueError(f"--policy: {run_dir} trained {cfg.env}, not cheetah-vel")
    qpos, qvel, _, tasks = episode_inputs(env, n, seed)
    run = policy_runner(env, agent, params, n, seed)
    rewards = reward_fn(env)
    results, ref = [], None
    for text in settings:
        label, opts, perturbed = parse_setting(text)
        q, v = (qpos, qvel) if perturbed is None else perturb(qpos, qvel, seed, perturbed)
        t0 = time.perf_counter()
        snaps, acts, warnings = run(host_models(env, opts, tasks, n), q, v, tasks)
        r, d = rewards(snaps, acts, tasks)
        stats = episode_stats(env, r, d, forward_velocity(env, snaps), warnings)
        if label == "ref":
            ref = stats
        its, ls, damp = resolved(type(env), opts)
        row = dict(robot="cheetah", env="cheetah-vel", engine="native+policy", setting=label, iterations=its,
                   ls_iterations=ls, eulerdamp=damp, perturbed=perturbed is not None, episodes=n, policy=run_dir,
                   policy_epoch=epoch, wall_s=round(time.perf_counter() - t0, 2), **compare(stats, ref))
        results.append(row)
        log(row)
    return results


def cost_settings(ref_iterations: int) -> list[str]:
    """The grid's distinct costs: iterations up to the MJCF's with line search 4 and 8, the reference
    (its 50 line-search iterations), and the old default (Euler damping off)."""
    its = [i for i in (1, 2, 4, 8) if i <= ref_iterations]
    return [f"{i},{ls}" for i in its for ls in (4, 8)] + ["ref", "1,8,noeuler"]


def cost_rows(robot, settings, batch: int, steps: int, repeats: int, log):
    """ms per control step of the env's own vmapped step (`experiments.speed.bench_ours`) at `batch`,
    per setting; the settings' samples interleave, so a change in the shared machine's load hits all alike."""
    import jax

    from envs.registry import env_class
    from experiments.speed import bench_ours

    cls = env_class(ROBOTS[robot][0])
    programs = {}
    for text in settings:
        label, opts, _ = parse_setting(text)
        t0 = time.perf_counter()
        programs[label] = (opts, bench_ours(cls(solver=opts), batch, steps, jax.random.PRNGKey(0)),
                           time.perf_counter() - t0)
    for _ in range(repeats):
        for _, prog, _ in programs.values():
            prog.sample()
    rows = []
    for label, (opts, prog, compile_s) in programs.items():
        its, ls, damp = resolved(cls, opts)
        row = dict(robot=robot, env=cls.name, setting=label, iterations=its, ls_iterations=ls, eulerdamp=damp,
                   batch=batch, steps=steps, repeats=repeats, ms_per_step=prog.best_ms,
                   build_and_compile_s=round(compile_s, 1))
        rows.append(row)
        log(row)
    return rows


ACTION_PATTERNS = ("uniform", "bangbang", "zero", "sine")


def _actions(pattern: int, key, t, batch: int, nu: int):
    """Actions [batch, nu] at control step t for a pattern's index in ACTION_PATTERNS: uniform in [-1, 1] each
    step (the floor's and the env benchmark's), its signs (bang-bang), zero, or a smooth periodic gait (each
    joint a sine of its own phase, each episode its own amplitude in [0.6, 1])."""
    import jax
    import jax.numpy as jnp

    k_u, k_amp = jax.random.split(key)
    u = jax.random.uniform(k_u, (batch, nu), minval=-1.0, maxval=1.0)
    sine = jnp.sin(0.5 * t + jnp.arange(nu)) * (0.6 + 0.4 * jax.random.uniform(k_amp, (batch, 1)))
    return jax.lax.switch(pattern, [lambda: u, lambda: jnp.sign(u), lambda: jnp.zeros_like(u), lambda: sine])


@contextlib.contextmanager
def _solver_trips():
    """A list that, for the programs traced inside, receives each episode's Newton iteration count per solve (its
    loop state's `solver_niter`, which MJX does not write back to Data) through a debug callback; under vmap the
    callback runs once per episode, so a vmapped physics step adds `batch` counts in order. A diagnostic:
    `envs.mjx_base.solver_while_loop` swaps MJX's loop while tracing; `solver_trips` checks the counts' number."""
    import jax

    from envs.mjx_base import solver_while_loop

    counts: list[int] = []

    def while_loop(cond, body, init):
        out = jax.lax.while_loop(cond, body, init)
        jax.debug.callback(lambda n: counts.append(int(n)), out.solver_niter)
        return out

    with solver_while_loop(while_loop):
        yield counts


def solver_trips(robot, settings, batch: int, steps: int, patterns, repeats: int, log):
    """Per setting and action pattern: the Newton iterations each physics step took, per episode and as the
    batch's maximum (what a vmapped step runs: MJX's solver loop goes on until every episode of the batch has
    converged or reached `iterations`), over `steps` control steps of `batch` episodes from the env's reset,
    and the ms per control step of the same program (traced without the counter) under each pattern, the
    patterns' samples interleaved and the best of `repeats` kept. With 1 iteration MJX runs no loop: 1 a step."""
    import jax
    import jax.numpy as jnp

    from envs.registry import env_class

    cls = env_class(ROBOTS[robot][0])
    rows = []
    for text in settings:
        if text == "default":  # the robot's own default (envs/README.md, "Solver options")
            label, opts, draw = text, cls.default_solver, None
        else:
            label, opts, draw = parse_setting(text)
        if draw is not None:
            raise ValueError(f"--niter: {text!r} is a perturbed start; give default, ref or I,L settings")
        env = cls(solver=opts)
        its, ls, damp = resolved(cls, opts)
        tasks = env.sample_tasks(jax.random.PRNGKey(1), batch)

        def episode(key, pattern, env=env, tasks=tasks):
            k0, k1 = jax.random.split(key)
            state = jax.vmap(env.reset)(jax.random.split(k0, batch), tasks)

            def body(carry, t):
                s, k = carry
                k, ka = jax.random.split(k)
                s = jax.vmap(env.step)(s, _actions(pattern, ka, t, batch, env.action_size), tasks)
                return (s, k), s.obs[:, 0]

            return jax.lax.scan(body, (state, k1), jnp.arange(steps, dtype=jnp.float32))[1]

        timed = jax.jit(episode)
        jax.block_until_ready(timed(jax.random.PRNGKey(0), 0))
        best = {p: float("inf") for p in patterns}
        for r in range(repeats):
            for p in patterns:
                t0 = time.perf_counter()
                jax.block_until_ready(timed(jax.random.PRNGKey(10 + r), ACTION_PATTERNS.index(p)))
                best[p] = min(best[p], time.perf_counter() - t0)
        per_pattern = {}
        if its == 1:
            per_pattern = {p: np.ones((steps * env.n_frames, batch), int) for p in patterns}
        else:
            # the env's MJX entry points are nested jits, cached once traced: clear them so that the counted
            # program traces the solver afresh inside the counter, and again so that no later program reuses it
            jax.clear_caches()
            with _solver_trips() as counts:
                counted = jax.jit(episode)
                for p in patterns:
                    counts.clear()
                    jax.block_until_ready(counted(jax.random.PRNGKey(0), ACTION_PATTERNS.index(p)))
                    jax.effects_barrier()
                    # one count per episode for the reset's forward pass, then one per episode and physics step
                    want = batch * (1 + steps * env.n_frames)
                    if len(counts) != want:
                        raise RuntimeError(f"--niter: the solver reported {len(counts)} iteration counts, "
                                           f"expected {want}: MJX's solver no longer runs as this counter assumes")
                    per_pattern[p] = np.asarray(counts[batch:]).reshape(steps * env.n_frames, batch)
            jax.clear_caches()
        for p in patterns:
            per = per_pattern[p]
            top = per.max(axis=1)
            row = {"robot": robot, "env": cls.name, "setting": label, "iterations": its, "ls_iterations": ls,
                   "eulerdamp": damp, "actions": p, "batch": batch, "steps": steps, "frames": env.n_frames,
                   "niter_mean": float(per.mean()), "niter_at_cap": float((per == its).mean()),
                   "batch_max_mean": float(top.mean()), "batch_at_cap": float((top == its).mean()),
                   "niter_counts": np.bincount(per.ravel(), minlength=its + 1).tolist(),
                   "ms_per_step": best[p] / steps * 1e3, "repeats": repeats}
            rows.append(row)
            log(row)
    return rows


def trips_table(rows) -> str:
    out = [("| robot | setting (it, ls) | batch | actions | iterations a step: mean per episode | per episode at the cap "
            "| batch's max: mean | batch's max at the cap | ms / control step |"),
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['robot']} | {r['setting']} ({r['iterations']}, {r['ls_iterations']}) | {r['batch']} "
                   f"| {r['actions']} "
                   f"| {r['niter_mean']:.2f} | {r['niter_at_cap']:.1%} | {r['batch_max_mean']:.2f} "
                   f"| {r['batch_at_cap']:.1%} | {r['ms_per_step']:.2f} |")
    return "\n".join(out)


def markdown(rows) -> str:
    head = ("| robot | env | engine | setting (it, ls) | mean return ± s.e. | Δ / ref s.e. | KS p (steps) "
            "| KS p (episodes) | mean v | mean length | unstable | pass | full H: Δ / ref s.e., KS p | full H pass |")
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        setting = f"{r['setting']} ({r['iterations']}, {r['ls_iterations']}{'' if r['eulerdamp'] else ', no Euler damping'})"
        lines.append(
            f"| {r['robot']} | {r['env']} | {r['engine']} | {setting} | {r['mean_return']:.2f} ± {r['se']:.2f} "
            f"| {r['diff_in_ref_se']:+.2f} | {r['ks_p']:.3g} | {r['ks_episode_p']:.3g} | {r['mean_velocity']:.3f} "
            f"| {r['mean_length']:.1f} | {r['unstable_episodes']} | {'pass' if r['passed'] else 'FAIL'} "
            f"| {r['full_diff_in_ref_se']:+.2f}, {r['full_ks_p']:.3g} | {'pass' if r['full_passed'] else 'FAIL'} |"
        )
    return "\n".join(lines)


def sawyer_table(rows) -> str:
    """The Sawyer arm's rows: the statistics, the final success rate and the hand's stray from the baseline's."""
    lines = ["| env | engine | setting (it, ls) | return ± s.e. | Δ / ref s.e. | KS p (distance to goal) "
             "| success rate (baseline's) | hand stray, mean / max (mm) | unstable | pass |", "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['engine']} | {r['setting']} ({r['iterations']}, {r['ls_iterations']}) "
            f"| {r['mean_return']:.2f} ± {r['se']:.2f} | {r['diff_in_ref_se']:+.2f} | {r['ks_p']:.3g} "
            f"| {r['success_rate']:.3f} ({r['ref_success_rate']:.3f}) "
            f"| {1e3 * r['hand_stray_mean']:.3g} / {1e3 * r['hand_stray_max']:.3g} | {r['unstable_episodes']} "
            f"| {'pass' if r['passed'] else 'FAIL'} |")
    return "\n".join(lines)


def yardstick(rows) -> str:
    """Per env: what the reference's perturbed copies give, draw by draw (the spread of the chaos itself)."""
    lines = ["| env | engine | draws | Δ / ref s.e. (min, max) | KS p steps (min, median) | KS p episodes (min) "
             "| draws failing | full H: Δ / ref s.e. (min, max), KS p (min) | full H draws failing |",
             "|" + "---|" * 9]
    keys = sorted({(r["env"], r["engine"]) for r in rows if r["perturbed"]}, key=lambda k: (k[1], k[0]))
    for env, engine in keys:
        draws = [r for r in rows if r["perturbed"] and r["env"] == env and r["engine"] == engine]
        d = np.array([r["diff_in_ref_se"] for r in draws])
        p = np.array([r["ks_p"] for r in draws])
        fd = np.array([r["full_diff_in_ref_se"] for r in draws])
        lines.append(
            f"| {env} | {engine} | {len(draws)} | {d.min():+.2f}, {d.max():+.2f} | {p.min():.3g}, {np.median(p):.3g} "
            f"| {min(r['ks_episode_p'] for r in draws):.3g} | {sum(not r['passed'] for r in draws)} "
            f"| {fd.min():+.2f}, {fd.max():+.2f}, {min(r['full_ks_p'] for r in draws):.3g} "
            f"| {sum(not r['full_passed'] for r in draws)} |"
        )
    return "\n".join(lines)


def parity_rows(robot, settings, seeds: int, steps: int, log):
    """Max |qpos, qvel| of MJX (x64) against native MuJoCo on the same options, per setting and start:
    `steps` control steps of uniform random actions from the env's reset noise (rand-params: one sampled task)."""
    import jax
    import jax.numpy as jnp

    from envs.base import take_task
    from envs.registry import env_class

    cls = env_class(ROBOTS[robot][0])
    rows = []
    for text in settings:
        label, opts, _ = parse_setting(text)
        env = cls(solver=opts)
        key = jax.random.PRNGKey(3)
        task = take_task(task_sample(env, 2, 3), 1)
        starts = [env.init_state(jax.random.fold_in(key, 100 + i)) for i in range(seeds)]
        qpos = np.stack([np.asarray(q, np.float64) for q, _ in starts])
        qvel = np.stack([np.asarray(v, np.float64) for _, v in starts])
        actions = np.random.default_rng(0).uniform(-1, 1, (seeds, steps, env.action_size))

        def episode(q, v, acts):
            s0 = env.reset_to(q, v, task)
            _, traj = jax.lax.scan(lambda s, a: (env.step(s, a, task),) * 2, s0, acts)
            return traj.physics.qpos, traj.physics.qvel

        mq, mv = jax.jit(jax.vmap(episode))(jnp.asarray(qpos), jnp.asarray(qvel), jnp.asarray(actions))
        batch = NativeBatch(env, [env.task_mj_model(task)] * seeds, qpos, qvel, steps)
        for t in range(steps):
            batch.step(actions[:, t])
        err = np.maximum(np.abs(np.asarray(mq) - batch.out["qpos"][:, 1:]).max((1, 2)),
                         np.abs(np.asarray(mv) - batch.out["qvel"][:, 1:]).max((1, 2)))
        its, ls, damp = resolved(cls, opts)
        row = dict(robot=robot, env=cls.name, setting=label, iterations=its, ls_iterations=ls, eulerdamp=damp,
                   steps=steps, dtype=str(mq.dtype), max_abs_err=[float(e) for e in err],
                   native_unstable=[int(w) for w in batch.warnings()])
        rows.append(row)
        log(row)
    return rows


def summary_table(stat_rows, cost_rows, skip_settings=()) -> str:
    """The README's table: per robot, env and setting, the statistics and pass/fail of both checks, with the
    setting's cost (matched on iterations, line search and Euler damping); the perturbed reference's draws
    folded into one row (their range); settings in `skip_settings` left out."""
    cost = {(r["robot"], r["iterations"], r["ls_iterations"], r["eulerdamp"]): r["ms_per_step"] for r in cost_rows}
    head = ("| robot | env | engine | option set (it, ls) | return ± s.e. | Δ / s.e. | KS p | H steps: Δ / s.e. "
            "| H steps: KS p | pass | ms / step |")
    lines = [head, "|" + "---|" * 11]
    seen = set()
    for r in stat_rows:
        key = (r["robot"], r["env"], r["engine"], r["setting"].split("#")[0])
        if key in seen or r["setting"] in skip_settings:
            continue
        seen.add(key)
        if r["perturbed"]:
            draws = [d for d in stat_rows if d["perturbed"] and (d["robot"], d["env"], d["engine"]) == key[:3]]

            def span(k, fmt):
                lo, hi = min(d[k] for d in draws), max(d[k] for d in draws)
                return f"{lo:{fmt}} to {hi:{fmt}}"

            fails = len(draws) - sum(d["passed"] and d["full_passed"] for d in draws)
            lines.append(
                f"| {r['robot']} | {r['env']} | {r['engine']} | ref + 1e-7 ({len(draws)} draws) "
                f"| {span('mean_return', '.2f')} | {span('diff_in_ref_se', '+.2f')} | {span('ks_p', '.2g')} "
                f"| {span('full_diff_in_ref_se', '+.2f')} | {span('full_ks_p', '.2g')} "
                f"| {fails} of {len(draws)} fail | |"
            )
            continue
        damp = "" if r["eulerdamp"] else ", Euler damping off"
        ms = cost.get((r["robot"], r["iterations"], r["ls_iterations"], r["eulerdamp"]))
        ok = r["passed"] and r["full_passed"]
        lines.append(
            f"| {r['robot']} | {r['env']} | {r['engine']} | {r['setting']} ({r['iterations']}, {r['ls_iterations']}{damp}) "
            f"| {r['mean_return']:.2f} ± {r['se']:.2f} | {r['diff_in_ref_se']:+.2f} | {r['ks_p']:.2g} "
            f"| {r['full_diff_in_ref_se']:+.2f} | {r['full_ks_p']:.2g} | {'pass' if ok else '**fail**'} "
            f"| {'' if ms is None else f'{ms:.2f}'} |"
        )
    return "\n".join(lines)


def write_rows(path: str, argv, rows, **extra) -> None:
    """The rows as JSON at `path`, with the command that made them, the date and `extra` (machine, versions)."""
    with open(path, "w") as f:
        json.dump({"command": "python -m experiments.physics " + " ".join(sys.argv[1:] if argv is None else argv),
                   "date": datetime.date.today().isoformat(), **extra, "rows": rows}, f, indent=1)


def timed_rows(out: str, argv, rows) -> int:
    """For the timing modes (--cost, --niter): print the machine, versions and commit, and write them with the
    rows to `out` if it is set."""
    from experiments.speed import git_commit, machine, versions

    meta = {"machine": machine(), "versions": versions(), "commit": git_commit()}
    print(meta)
    if out:
        write_rows(out, argv, rows, **meta)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.physics", description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", default=",".join(ROBOTS), help=f"comma-separated, of {', '.join(ROBOTS)}")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seed", type=int, default=0, help="starts, actions and tasks")
    p.add_argument("--settings", default="", help="semicolon-separated (ref;ref+1e-7;1,8;2,ref;...); "
                   "default: the grid of the module docstring")
    p.add_argument("--perturbations", type=int, default=8,
                   help="perturbed copies of the reference in the default grid (the yardstick's draws)")
    p.add_argument("--mjx", default="", help="semicolon-separated settings to rerun in MJX (slow: compiles)")
    p.add_argument("--policy", default="", help="a cheetah-vel run directory: add its policy's episodes")
    p.add_argument("--policy-only", action="store_true", help="only the policy's episodes")
    p.add_argument("--cost", action="store_true",
                   help="instead of statistics: ms per control step of each setting's env.step in MJX, vmapped")
    p.add_argument("--niter", action="store_true",
                   help="instead of statistics: the Newton iterations a physics step takes in MJX, per episode and "
                   "as the vmapped batch's maximum, and the ms per control step, per setting and --actions")
    p.add_argument("--actions", default=",".join(ACTION_PATTERNS),
                   help=f"--niter: action patterns, of {', '.join(ACTION_PATTERNS)}")
    p.add_argument("--batch", type=int, default=64, help="--cost, --niter: episodes stepped together")
    p.add_argument("--steps", type=int, default=20,
                   help="--cost: control steps per timed scan; --niter: control steps from the reset (e.g. 200)")
    p.add_argument("--repeats", type=int, default=5, help="--cost, --niter: interleaved samples, best kept")
    p.add_argument("--out", default="", help="JSON file for every row (with the command and date)")
    p.add_argument("--parity", action="store_true",
                   help="instead of statistics: MJX (x64) against native MuJoCo on the same options, per setting")
    p.add_argument("--parity-seeds", type=int, default=6, help="--parity: starts per setting")
    p.add_argument("--parity-steps", type=int, default=20, help="--parity: control steps")
    p.add_argument("--table", nargs="+", metavar="JSON",
                   help="instead of running: print the summary table of these --out files (statistics and --cost); "
                   "--settings then names settings to leave out")
    args = p.parse_args(argv)
    if args.table:
        stats, costs, trips = [], [], []
        for path in args.table:
            with open(path) as f:
                rows = json.load(f)["rows"]
            if rows and "niter_mean" in rows[0]:  # --niter's
                trips.extend(rows)
                continue
            (costs if rows and "ms_per_step" in rows[0] else stats).extend(rows)
        if trips:
            print(trips_table(trips))
            if not (stats or costs):
                return 0
            print()
        skip = [t for t in args.settings.split(";") if t]
        arm = [r for r in stats if "hand_stray_max" in r]
        print(summary_table([r for r in stats if r not in arm], costs, skip))
        if arm:
            print()
            print(sawyer_table([r for r in arm if r["setting"] not in skip]))
        return 0

    from envs.registry import env_class

    robots = [r for r in args.robots.split(",") if r]
    bad = [r for r in robots if r not in ROBOTS]
    if bad:
        p.error(f"--robots: unknown {', '.join(bad)}; allowed: {', '.join(ROBOTS)}")

    def grid(robot):
        if args.settings:
            return args.settings.split(";")
        its = resolved(env_class(ROBOTS[robot][0]), parse_setting("ref")[1])[0]
        return default_settings(its, args.perturbations)

    def log(row):
        print(json.dumps({k: v for k, v in row.items() if k not in ("returns",)}), flush=True)

    rows = []
    if args.parity and any(r in SAWYER for r in robots):
        p.error("--parity: the Sawyer's MJX-against-native parity is tests/test_metaworld.py's (Meta-World's reset "
                "and mocap control); leave sawyer-reach and sawyer-reach-wall out")
    if args.parity:
        import jax

        jax.config.update("jax_enable_x64", True)  # parity to round-off: float64 in both engines
        for robot in robots:
            rows += parity_rows(robot, args.settings.split(";"), args.parity_seeds, args.parity_steps, log)
        print("| robot | setting (it, ls) | max abs qpos, qvel error per start | native instability warnings |")
        print("|---|---|---|---|")
        for r in rows:
            errs = ", ".join(f"{e:.1e}" for e in r["max_abs_err"])
            print(f"| {r['robot']} | {r['setting']} ({r['iterations']}, {r['ls_iterations']}) | {errs} "
                  f"| {sum(r['native_unstable'])} |")
        if args.out:
            write_rows(args.out, argv, rows)
        return 0
    if args.niter:
        patterns = [a for a in args.actions.split(",") if a]
        bad = [a for a in patterns if a not in ACTION_PATTERNS]
        if bad or not patterns:
            p.error(f"--actions: unknown {', '.join(bad) or '(none given)'}; allowed: {', '.join(ACTION_PATTERNS)}")
        if any(r in SAWYER for r in robots):
            p.error("--niter: the Sawyer arm's episodes are mocap-driven; leave sawyer-reach and sawyer-reach-wall "
                    "out")
        if args.batch < 1 or args.steps < 1 or args.repeats < 1:
            p.error("--batch, --steps and --repeats must be at least 1")
        for robot in robots:
            settings = args.settings.split(";") if args.settings else ["default"]  # the robot's own
            rows += solver_trips(robot, settings, args.batch, args.steps, patterns, args.repeats, log)
        print(trips_table(rows))
        return timed_rows(args.out, argv, rows)
    if args.cost:
        for robot in robots:
            its = resolved(env_class(ROBOTS[robot][0]), parse_setting("ref")[1])[0]
            settings = args.settings.split(";") if args.settings else cost_settings(its)
            rows += cost_rows(robot, settings, args.batch, args.steps, args.repeats, log)
        print("| robot | env | setting (it, ls) | ms / control step |\n|---|---|---|---|")
        for r in rows:
            print(f"| {r['robot']} | {r['env']} | {r['setting']} ({r['iterations']}, {r['ls_iterations']}"
                  f"{'' if r['eulerdamp'] else ', no Euler damping'}) | {r['ms_per_step']:.2f} |")
        return timed_rows(args.out, argv, rows)
    mjx = [s for s in args.mjx.split(";") if s]
    if grid(robots[0])[0] != "ref":
        p.error("--settings: every row is compared with the native reference, so 'ref' comes first")
    if not args.policy_only:
        for robot in robots:
            rows += robot_rows(robot, grid(robot), args.episodes, args.seed, mjx, log)
    if args.policy:
        rows += policy_rows(args.policy, grid("cheetah"), args.episodes, args.seed, log)
    print(markdown(rows))
    print()
    print(yardstick(rows))
    arm = [r for r in rows if "hand_stray_max" in r]
    if arm:
        print()
        print(sawyer_table(arm))
    if args.out:
        write_rows(args.out, argv, rows)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
