"""The MetaCURE family's update: gradient routing, the per-task oracles, the intrinsic reward, the online beliefs
against the trained ones, the buffer writes and the meta-test. Tiny point robot, both algorithms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from globex_jax.algos.globex_metacure.context import prefix_posteriors
from globex_jax.algos.metacure.context import belief_positions, path_tokens
from globex_jax.algos.metacure.hyper import MetaCureHyper
from globex_jax.algos.metacure.trainer import MetaCureTrainer
from globex_jax.replay import transition_context
from globex_jax.run import seed_keys
from globex_jax.trainer import adam_step
from tests.conftest import tiny_config

# GLOBEX-MetaCURE's variant of each test in the slow tier: MetaCURE's covers the code they share in `make test`
ALGOS = ("metacure", pytest.param("globex-metacure", marks=pytest.mark.slow))


class Setup:
    def __init__(self, algo, **overrides):
        self.cfg, self.env = tiny_config(algo=algo, **overrides)
        self.trainer = MetaCureTrainer(self.cfg, self.env)
        keys = seed_keys(0)
        self.train_tasks, self.test_tasks = self.env.task_banks(keys.tasks, self.cfg.num_train_tasks,
                                                                self.cfg.num_test_tasks)
        self.state = jax.jit(self.trainer.init)(keys.run, self.train_tasks, self.test_tasks)
        self.hyper = MetaCureHyper.from_config(self.cfg)
        self.batch = jax.jit(self.trainer.sample_batch)(self.state, jax.random.PRNGKey(0))
        self.nop = {n: 0.0 for n in self.trainer.loss_names()}


@pytest.fixture(scope="module", params=ALGOS)
def mc(request):
    return Setup(request.param)


def _reached(grads) -> set:
    return {k for k, g in grads.items() if any(bool(jnp.any(x != 0)) for x in jax.tree.leaves(g))}


def test_gradient_routing(mc):
    """Each loss, as the update computes it from all parameters (beliefs and latents from the encoder), reaches
    only its own parameters: the encoder gets gradient from L_Q and its own loss only."""
    t, st, b, h = mc.trainer, mc.state, mc.batch, mc.hyper
    p = st.params
    globex = mc.cfg.algo == "globex-metacure"
    enc = {"enc_g"} if globex else {"enc"}

    def views(params):
        return t.joint_loss(params, st.target_v, b, h, mc.nop)[1]

    names = ("q",) + (("transition", "kl_g", "kl_l", "mi") if globex else ("kl",))
    jac = jax.jit(jax.jacrev(lambda params: jnp.stack([views(params)[0][n] for n in names])))(p)
    reached = {n: _reached(jax.tree.map(lambda x, i=i: x[i], jac)) for i, n in enumerate(names)}
    assert reached["q"] == enc | {"q1", "q2"}, "L_Q reaches Q1, Q2 and, through z_j, the (global) encoder only"
    if globex:
        assert reached["transition"] == {"enc_g", "enc_l", "dec"}
        assert reached["kl_g"] == {"enc_g"} and reached["kl_l"] == {"enc_l"}
        assert reached["mi"] == {"enc_g", "enc_l"}, "L_MI holds g fixed"
        club = jax.jit(jax.grad(lambda params: t.model.club_loss(params["club"], t.model.encode(params, b))))(p)
        assert _reached(club) == {"club"}, "vCLUB trains g on stop-gradient inputs"
    else:
        assert reached["kl"] == {"enc"}

    def pi_losses(params):
        z = views(params)[1]["z"]
        return t.actor_losses(params["policy"], params["v"], (params["q1"], params["q2"]), b.rl.obs, z, b.key_pi,
                              0.0, 0.0)

    def exploration(params):
        v = views(params)[1]
        post = t.model.post_beliefs(params, b)
        rows, r_int, y_e = t.exploration_target(params, st.target_v_e, v["belief"], post, b, h)
        l_pi, l_v = t.actor_losses(params["policy_e"], params["v_e"], (params["q1_e"], params["q2_e"]), rows.obs,
                                   v["belief"], b.key_pi_e, 0.0, 0.0)
        return dict(q_e=t.exploration_q_loss(params, rows, v["belief"], y_e), policy_e=l_pi, v_e=l_v)

    def predictors(params):
        return t.predictor_losses(params, views(params)[1]["belief"], b, mc.nop)["dec_r"]

    grad = lambda f: _reached(jax.jit(jax.grad(f))(p))  # noqa: E731
    assert grad(lambda q: pi_losses(q)[1]) == {"v"}
    assert grad(lambda q: pi_losses(q)[0]) <= {"policy", "q1", "q2"} and "policy" in grad(lambda q: pi_losses(q)[0])
    assert grad(predictors) == {"dec_r"}, "the predictors see stop-gradient beliefs"
    assert grad(lambda q: exploration(q)["q_e"]) == {"q1_e", "q2_e"}, \
        "pi_e's critic: its target (intrinsic reward, b'_j, V_e target) is stop-gradient"
    assert grad(lambda q: exploration(q)["v_e"]) == {"v_e"}
    pol_e = grad(lambda q: exploration(q)["policy_e"])
    assert "policy_e" in pol_e and pol_e <= {"policy_e", "q1_e", "q2_e"}
    one = jax.tree.map(lambda x: x[0], p["oracle_r"])
    g = jax.jit(jax.grad(lambda o: t.oracle_loss("oracle_r", o, 0, b.rl.obs[0], b.rl.action[0], b.rl.reward[0])))(one)
    assert _reached({"oracle_r": g}) == {"oracle_r"}


def test_one_update_changes_every_group(mc):
    new, metrics = jax.jit(mc.trainer.update)(mc.state, mc.hyper, jax.random.PRNGKey(3))
    for name, old in mc.state.params.items():
        if name == "oracle_r":  # per task: only the meta-batch's tasks' networks move
            continue
        diffs = jax.tree.map(lambda a, c: jnp.max(jnp.abs(a - c)), new.params[name], old)
        assert max(float(d) for d in jax.tree.leaves(diffs)) > 0, name
    assert int(new.grad_steps) == 1
    for target in ("target_v", "target_v_e"):
        moved = jax.tree.map(lambda a, c: jnp.max(jnp.abs(a - c)), getattr(new, target), getattr(mc.state, target))
        assert max(float(d) for d in jax.tree.leaves(moved)) > 0, target
    assert set(metrics) == set(mc.trainer.loss_names()) | {"r_int"}
    assert all(bool(jnp.isfinite(v)) for v in metrics.values())


@pytest.mark.parametrize("tasks", [[1, 1, 0, 1], [2, 0, 1, 0], [0, 1, 2, 3]])
def test_per_task_oracle_steps_once_per_occurrence_in_order(tasks):
    """MetaCURE's one optimiser per task's oracle: a task drawn k times takes k Adam steps, one on each of its
    rows in meta-batch order; undrawn tasks' networks and Adam states stay as they were."""
    cfg, env = tiny_config(algo="metacure", meta_batch=4, num_train_tasks=5)
    t = MetaCureTrainer(cfg, env)
    params = t.nets.init(jax.random.PRNGKey(0))
    opt = t._init_opt(dict(params, enc=params["v"]))
    h = MetaCureHyper.from_config(cfg)
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    M, N = 4, cfg.batch_size
    rl = type("Rows", (), dict(obs=jax.random.normal(k[0], (M, N, env.obs_size)),
                               action=jax.random.normal(k[1], (M, N, env.action_size)),
                               reward=jax.random.normal(k[2], (M, N))))
    batch = type("B", (), dict(tasks=jnp.asarray(tasks), rl=rl))
    new_p, new_o, loss = jax.jit(lambda p, o: t._oracle_step(p, o, "oracle_r", batch, rl.reward, h, 0.0))(
        params, opt)
    take = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    want_p = [take(params["oracle_r"], i) for i in range(5)]
    want_o = [take(opt["oracle"]["oracle_r"], i) for i in range(5)]
    losses = []
    for row, i in enumerate(tasks):  # MetaCURE's loop: one step per row, in order
        f = lambda o: t.oracle_loss("oracle_r", o, i, rl.obs[row], rl.action[row], rl.reward[row])  # noqa: E731
        losses.append(f(want_p[i]))
        want_p[i], want_o[i] = adam_step(want_p[i], jax.grad(f)(want_p[i]), want_o[i], h.lr_oracle)
    for i in range(5):
        for a, c in zip(jax.tree.leaves(take(new_p["oracle_r"], i)), jax.tree.leaves(want_p[i])):
            np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-7, err_msg=f"task {i}")
    np.testing.assert_array_equal(new_o["oracle"]["oracle_r"].count, np.bincount(tasks, minlength=5))
    np.testing.assert_allclose(loss, np.mean(losses), rtol=1e-5)


def _constant(params, value):
    """An MLP's parameters with every weight 0 and its output bias `value`: it outputs `value` everywhere."""
    params = jax.tree.map(jnp.zeros_like, params)
    layers = params["params"]
    last = max(layers, key=lambda k: int(k.split("_")[1]))
    layers[last]["bias"] = layers[last]["bias"] + value
    return params


@pytest.mark.parametrize("oracle,dynamics", [("per_task", False), ("one_hot", True)])
def test_intrinsic_reward_of_constant_predictors(oracle, dynamics):
    """D_r = 3 everywhere and B_r(task i) = i: r_int = (3 - r)^2 - (i - r)^2 per row, whatever the belief; with
    consider_dynamics the next-state terms add mean_d (2 - s')^2 - mean_d (0 - s')^2."""
    cfg, env = tiny_config(algo="metacure", oracle=oracle, consider_dynamics=dynamics)
    t = MetaCureTrainer(cfg, env)
    p = t.nets.init(jax.random.PRNGKey(0))
    p["dec_r"] = _constant(p["dec_r"], 3.0)
    if oracle == "per_task":
        p["oracle_r"] = _constant(p["oracle_r"], jnp.arange(cfg.num_train_tasks, dtype=jnp.float32)[:, None])
    else:  # one network on [one-hot(task), s, a]: the one-hot row of its first layer carries the task's value
        p["oracle_r"] = jax.tree.map(jnp.zeros_like, p["oracle_r"])
    if dynamics:
        p["dec_s"], p["oracle_s"] = _constant(p["dec_s"], 2.0), jax.tree.map(jnp.zeros_like, p["oracle_s"])
    M, N, O, A = 3, 4, env.obs_size, env.action_size
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    rows = type("Rows", (), dict(obs=jax.random.normal(k[0], (M, N, O)), action=jax.random.normal(k[1], (M, N, A)),
                                 reward=jax.random.normal(k[2], (M, N)), next_obs=jax.random.normal(k[3], (M, N, O))))
    tasks = jnp.array([2, 0, 1])
    r_int = t.intrinsic(p, tasks, rows, jax.random.normal(k[0], (M, N, t.model.belief_size)))
    value = np.asarray(tasks, np.float64)[:, None] if oracle == "per_task" else 0.0
    r = np.asarray(rows.reward, np.float64)
    want = (3.0 - r) ** 2 - (value - r) ** 2
    if dynamics:
        s = np.asarray(rows.next_obs, np.float64)
        want = want + np.mean((2.0 - s) ** 2, -1) - np.mean(s**2, -1)
    np.testing.assert_allclose(r_int, want, rtol=1e-5, atol=1e-5)


def _lane(t, params, task, key, deterministic=False):
    return jax.jit(lambda p, tk, k: t.rollouts.explore_lane(p, tk, k, deterministic))(params, task, key)


@pytest.mark.parametrize("algo,overrides", [("metacure", {}), ("metacure", dict(encoder="lstm")),
                                            ("metacure", dict(belief_every=3)), ("globex-metacure", {})])
def test_online_belief_is_the_trained_one(algo, overrides):
    """pi_e's belief at every step of a meta-episode is the encoder recomputed on the prefix: the trained belief at
    pos(k) of the stored path's tokens (GLOBEX-MetaCURE: the prefix's product of Gaussians and q_l of the previous
    transition), held between refreshes with belief_every > 1; pi's belief after it is the last position's."""
    cfg, env = tiny_config(algo=algo, **overrides)
    t = MetaCureTrainer(cfg, env)
    m = t.model
    params = dict(m.init(jax.random.PRNGKey(0)), **t.nets.init(jax.random.PRNGKey(1)))
    task = jax.tree.map(lambda x: x[0], env.sample_tasks(jax.random.PRNGKey(2), 1))
    lane = _lane(t, params, task, jax.random.PRNGKey(3))
    H, E = env.episode_length, cfg.exploration_episodes
    rows = lane.transitions
    if algo == "metacure":
        mu, var = m.sequence(params, path_tokens(rows, H, E * (H + 1)))
        pos = belief_positions(E * H, H)
        held = pos.copy()
        if cfg.belief_every > 1:  # refreshed at each episode start and every belief_every steps
            k = np.arange(E * H)
            refresh = (k % H == 0) | (k % cfg.belief_every == 0)
            held = pos[np.maximum.accumulate(np.where(refresh, k, 0))]
        want = np.concatenate([mu[held], var[held]], -1)
        post = mu[-1], var[-1]
    else:
        c = transition_context(rows, m.use_next_obs)
        pre_mu, pre_var, post_mu, post_var = prefix_posteriors(*m.enc_g.apply(params["enc_g"], c))
        mu_l, var_l = m.enc_l.apply(params["enc_l"], rows.prev_context)
        want = np.concatenate([pre_mu, pre_var, mu_l, var_l], -1)
        post = post_mu[-1], post_var[-1]
        np.testing.assert_array_equal(np.asarray(rows.prev_context)[np.arange(E) * H], 0.0)
    np.testing.assert_allclose(lane.belief, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(lane.post_mu, post[0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(lane.post_var, post[1], rtol=1e-4, atol=1e-5)


def test_post_beliefs_under_both_pairings():
    """pair_rl_with_context_rows (MetaCURE's code): b'_j from a pass over the sequence without its reset token;
    false: the sequence's own position pos(j) + 1, the belief after row j."""
    out = {}
    for pair in (True, False):
        cfg, env = tiny_config(algo="metacure", pair_rl_with_context_rows=pair)
        t = MetaCureTrainer(cfg, env)
        params = t.model.init(jax.random.PRNGKey(0))
        lane = _lane(t, dict(params, **t.nets.init(jax.random.PRNGKey(1))),
                     jax.tree.map(lambda x: x[0], env.sample_tasks(jax.random.PRNGKey(2), 1)), jax.random.PRNGKey(3))
        paths = jax.tree.map(lambda x: x[None], lane.transitions)
        batch = type("B", (), dict(paths=paths))
        out[pair] = np.asarray(t.model.post_beliefs(params, batch))[0]
        tok = path_tokens(paths, env.episode_length, t.model.T_ctx)
        pos = t.model.pos
        mu, var = t.model.sequence(params, tok[:, 1:] if pair else tok)
        idx = pos if pair else pos + 1
        np.testing.assert_allclose(out[pair], np.concatenate([mu[0, idx], var[0, idx]], -1), rtol=1e-5, atol=1e-6)
    assert not np.allclose(out[True], out[False])


def test_write_counts_rows_paths_and_env_steps(mc):
    t, st, cfg = mc.trainer, mc.state, mc.cfg
    s = t.sizes
    new = jax.jit(t.write)(st)
    draws = np.asarray(st.pending.draws)
    times = np.bincount(draws, minlength=cfg.num_train_tasks)
    per_draw = (s.X * s.E + s.P + s.Q + s.R) * s.H
    np.testing.assert_array_equal(new.rl.count, (s.X0 * s.E + s.I) * s.H + times * per_draw)
    np.testing.assert_array_equal(new.enc.count, s.X0 + times * s.X)
    assert int(new.env_steps) == int(st.env_steps) + cfg.tasks_per_epoch * per_draw
    assert int(st.env_steps) == cfg.num_train_tasks * (s.X0 * s.E + s.I) * s.H
    # The encoder buffer holds pi_e's paths only: the pending ones, appended after the initial ones.
    d = int(draws[0])
    start = s.X0 + int(np.sum(draws[:0] == d)) * s.X
    np.testing.assert_array_equal(new.enc.data.obs[d, start: start + s.X], st.pending.explore.obs[0])


def test_meta_test_adapts_with_the_exploration_belief(mc):
    t, st, cfg = mc.trainer, mc.state, mc.cfg
    res = jax.jit(t.evaluate)(st.params, st.test_tasks, jax.random.PRNGKey(7))
    T, E, H = cfg.num_test_tasks, cfg.exploration_episodes, mc.env.episode_length
    assert res["explore_return"].shape == (T, E) and res["adapt_return"].shape == (T,)
    np.testing.assert_allclose(res["adapt_return"], np.asarray(res["adapt_transitions"].reward).sum(-1), rtol=1e-5)
    np.testing.assert_allclose(res["all_episode_return"],
                               (np.asarray(res["explore_return"]).sum(-1) + res["adapt_return"]) / (E + 1), rtol=1e-5)
    for i in range(T):
        rows = jax.tree.map(lambda x: x[i].reshape((E * H,) + x.shape[3:]), res["explore_transitions"])
        if cfg.algo == "metacure":
            mu, var = t.model.sequence(st.params, path_tokens(rows, H, E * (H + 1)))
            mu, var = mu[-1], var[-1]
        else:
            c = transition_context(rows, t.model.use_next_obs)
            mu, var = (x[-1] for x in prefix_posteriors(*t.model.enc_g.apply(st.params["enc_g"], c))[2:])
        np.testing.assert_allclose(res["adapt_zg_mu"][i], mu, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(res["adapt_zg_var"][i], var, rtol=1e-4, atol=1e-5)
    # The exploration acts with tanh of pi_e's mean and the point robot starts at the origin, so another key
    # gives the same exploration.
    again = jax.jit(t.evaluate)(st.params, st.test_tasks, jax.random.PRNGKey(8))
    np.testing.assert_allclose(again["explore_transitions"].action, res["explore_transitions"].action, rtol=1e-5,
                               atol=1e-6)
