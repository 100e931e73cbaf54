"""The fused update: gradient routing, KL_l's stored predecessor, vCLUB's own step, and Algorithm 2 under both
belief protocols."""

import jax
import jax.numpy as jnp
import numpy as np

from globex_jax.config import LOSS_NAMES
from globex_jax.distributions import kl_normal, product_of_gaussians
from globex_jax.replay import transition_context
from globex_jax.trainer import Trainer
from tests.conftest import tiny_config

NO_POISON = {n: 0.0 for n in LOSS_NAMES}


def _batch(tiny, seed=0):
    return jax.jit(tiny.trainer.sample_batch)(tiny.state, jax.random.PRNGKey(seed))


def _zero(tree):
    return all(bool(jnp.all(x == 0)) for x in jax.tree.leaves(tree))


def test_gradient_routing(tiny):
    t, st, b = tiny.trainer, tiny.state, _batch(tiny)
    p = st.params

    def term(name):
        return lambda params: t.joint_loss(params, st.target_v, b, tiny.hyper, NO_POISON)[1][0][name]

    g_q = jax.grad(term("q"))(p)
    assert _zero(g_q["enc_l"]), "the local encoder must get no gradient from L_Q"
    assert not _zero(g_q["enc_g"]), "the global encoder must get gradient from L_Q"
    assert _zero(g_q["club"])
    zg = t.joint_loss(p, st.target_v, b, tiny.hyper, NO_POISON)[1][1]

    def actor(params):
        l_pi, l_v = t.actor_losses(params["policy"], params["v"], params, b, zg, NO_POISON)
        return l_pi + l_v

    g_a = jax.grad(actor)(p)
    assert _zero(g_a["enc_l"]) and _zero(g_a["enc_g"]), "no encoder gradient from L_V or L_pi"
    g_all = jax.grad(lambda params: t.joint_loss(params, st.target_v, b, tiny.hyper, NO_POISON)[0])(p)
    assert _zero(g_all["club"]), "vCLUB parameters must change only through their own loss"
    assert not _zero(g_all["enc_l"]) and not _zero(g_all["dec"])
    g_club = jax.grad(lambda gp: t.club_loss(gp, t.encode(p, b)))(p["club"])
    assert not _zero(g_club)
    assert _zero(jax.grad(lambda params: t.club_loss(p["club"], t.encode(params, b)))(p)), \
        "L_vCLUB trains g on stop-gradient inputs"


def test_club_params_change_after_one_step(tiny):
    new, _ = tiny.update(tiny.state, tiny.hyper, jax.random.PRNGKey(3))
    for name in ("club", "enc_g", "enc_l", "dec", "q1", "q2", "v", "policy"):
        diffs = jax.tree.map(lambda a, b: jnp.max(jnp.abs(a - b)), new.params[name], tiny.state.params[name])
        assert max(float(d) for d in jax.tree.leaves(diffs)) > 0, name
    assert int(new.grad_steps) == 1


def test_kl_local_uses_stored_predecessor(tiny):
    t, st, b = tiny.trainer, tiny.state, _batch(tiny, seed=5)
    aux = t.joint_loss(st.params, st.target_v, b, tiny.hyper, NO_POISON)[1][0]
    c = transition_context(b.ctx, t.use_next_obs)
    mu, var = t.nets.enc_l.apply(st.params["enc_l"], c)
    mu_p, var_p = t.nets.enc_l.apply(st.params["enc_l"], np.asarray(b.ctx.prev_context))
    mu, var, mu_p, var_p = (np.asarray(x, np.float64) for x in (mu, var, mu_p, var_p))
    by_hand = 0.5 * np.sum(np.log(var_p / var) + (var + (mu - mu_p) ** 2) / var_p - 1.0)
    np.testing.assert_allclose(aux["kl_l"], by_hand, rtol=1e-4)
    # Episode starts have a zero predecessor, so their prior is q_l(.|0).
    first = np.asarray(b.ctx.is_first) > 0
    assert first.any()
    np.testing.assert_array_equal(np.asarray(b.ctx.prev_context)[first], 0.0)
    assert float(jnp.sum(kl_normal(mu, var, mu_p, var_p))) > 0


def test_evaluation_explores_with_prior_then_adapts_with_posterior(tiny):
    t, st = tiny.trainer, tiny.state
    res = jax.jit(t.evaluate)(st.params, st.test_tasks, jax.random.PRNGKey(7))
    E, L = tiny.cfg.exploration_episodes, tiny.cfg.latent_dim
    n = tiny.cfg.num_test_tasks
    np.testing.assert_array_equal(res["explore_zg_mu"], np.zeros((n, E, L)))
    np.testing.assert_array_equal(res["explore_zg_var"], np.ones((n, E, L)))
    for i in range(n):
        ctx = transition_context(jax.tree.map(lambda x: x[i], res["explore_transitions"]), t.use_next_obs)
        mu_n, var_n = t.nets.enc_g.apply(st.params["enc_g"], ctx.reshape(-1, ctx.shape[-1]))
        mu, var = product_of_gaussians(mu_n, var_n)
        np.testing.assert_allclose(res["adapt_zg_mu"][i], mu, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(res["adapt_zg_var"][i], var, rtol=1e-4)
    assert res["adapt_return"].shape == (n,) and res["explore_return"].shape == (n, E)
    np.testing.assert_allclose(res["adapt_return"], np.asarray(res["adapt_transitions"].reward).sum(-1), rtol=1e-5)


def _posterior(tr, params, res, i):
    """The global posterior of test task i's exploration transitions, computed here from the encoder."""
    ctx = transition_context(jax.tree.map(lambda x: x[i], res["explore_transitions"]), tr.use_next_obs)
    return product_of_gaussians(*tr.nets.enc_g.apply(params["enc_g"], ctx.reshape(-1, ctx.shape[-1])))


def _protocols(algo="globex", **overrides):
    """Both protocols' evaluation of 4 test tasks with freshly initialised networks: (trainer, params, tasks,
    {protocol: per-task results})."""
    cfg, env = tiny_config(algo=algo, num_test_tasks=4, **overrides)
    tr = Trainer(cfg, env)
    params = tr.nets.init(jax.random.PRNGKey(0))
    tasks = env.sample_tasks(jax.random.PRNGKey(1), cfg.num_test_tasks)
    key = jax.random.PRNGKey(2)
    return tr, params, tasks, dict(reset=jax.jit(tr.evaluate)(params, tasks, key),
                                   chain=jax.jit(tr.evaluate_chained)(params, tasks, key))


def test_exploration_z_g_is_drawn_from_the_prior_or_the_previous_test_task_s_posterior():
    """eval_belief=reset: every test task's exploration episodes sample z_g from N(0, I). chain: test task 0's
    from N(0, I), test task k's from test task k - 1's posterior, the one its adaptation episode sampled from.
    Under both, a task's adaptation posterior is that of its own exploration transitions alone."""
    tr, params, _, res = _protocols()
    T, E, L = 4, tr.cfg.exploration_episodes, tr.cfg.latent_dim
    prior = np.zeros((E, L)), np.ones((E, L))
    for protocol, r in res.items():
        assert r["explore_zg_mu"].shape == (T, E, L) and r["adapt_return"].shape == (T,), protocol
        for k in range(T):
            if protocol == "reset" or k == 0:
                mu, var = prior
            else:
                mu = np.broadcast_to(r["adapt_zg_mu"][k - 1], (E, L))
                var = np.broadcast_to(r["adapt_zg_var"][k - 1], (E, L))
            np.testing.assert_array_equal(r["explore_zg_mu"][k], mu, err_msg=f"{protocol}, task {k}")
            np.testing.assert_array_equal(r["explore_zg_var"][k], var, err_msg=f"{protocol}, task {k}")
            post = _posterior(tr, params, r, k)
            np.testing.assert_allclose(r["adapt_zg_mu"][k], post[0], rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(r["adapt_zg_var"][k], post[1], rtol=1e-4)
    # The posteriors are far enough from the prior that the chained beliefs differ from it.
    assert np.abs(np.asarray(res["chain"]["adapt_zg_var"][:-1]) - 1.0).max() > 0.1


def test_chained_exploration_episodes_act_on_the_previous_posterior():
    """What the episodes ran on, not only what the passes recorded: with PEARL (no z_l) and the Fig. 10
    ablation (the policy sees [mu, var] of z_g, not a sample) an evaluation episode of the point robot is a
    deterministic function of its task and its z_g distribution, so chained test task k's exploration is an
    episode run on test task k - 1's posterior."""
    from envs.base import take_task
    from globex_jax.rollout import make_episode_fn

    tr, params, tasks, res = _protocols("pearl", sample_global_embedding=False)
    episode = jax.jit(make_episode_fn(tr.agent, deterministic=True, auto_reset=False))
    L = tr.cfg.latent_dim
    for protocol, r in res.items():
        for k in range(4):
            belief = ((jnp.zeros(L), jnp.ones(L)) if protocol == "reset" or k == 0
                      else (r["adapt_zg_mu"][k - 1], r["adapt_zg_var"][k - 1]))
            ep = episode(params, take_task(tasks, k), jax.random.PRNGKey(9), *belief)
            for e in range(tr.cfg.exploration_episodes):
                np.testing.assert_allclose(r["explore_transitions"].action[k, e], ep.transitions.action,
                                           rtol=1e-5, atol=1e-6, err_msg=f"{protocol}, task {k}")
    actions = {p: np.asarray(r["explore_transitions"].action[1:]) for p, r in res.items()}
    assert not np.allclose(actions["chain"], actions["reset"])


def test_skipped_evaluation_leaves_the_training_trajectory_unchanged():
    """eval_every=2 runs the evaluation episodes only on evaluation epochs; the collection (same keys, each
    part of the rollout gives what it would give alone) and so the training are those of eval_every=1.

    Exact (bit for bit): the losses and counters of every epoch and the final state. To rtol 1e-6 and atol
    1e-5: an evaluation epoch's three summary scalars. They are reductions over the test episodes (T = 2 tasks,
    E = 2 exploration episodes), made inside the cond's branch with eval_every=2 and outside it with
    eval_every=1, and XLA may order those sums differently (seen: explore_return 1 float32 ulp apart). The
    returns have one sign (the point robot's rewards are negative distances) and a size near 20, so a
    reordered mean of 4 is within a few ulps (rtol 1e-6 is about 8); atol 1e-5, about 1e-6 of the returns'
    size, covers the std, whose rounding scales with the returns rather than with itself.
    """
    from tests.conftest import runs_at_eval_every

    runs = runs_at_eval_every("globex", epochs=4)
    (s1, m1), (s2, m2) = runs[1], runs[2]
    summary = ("adapt_return", "adapt_return_std", "explore_return")
    for e, (a, b) in enumerate(zip(m1, m2)):
        assert set(a) == set(b)
        evaluated = e in (1, 3)  # (e + 1) % 2 == 0, and the last epoch
        assert not evaluated or np.all(a["adapt_return"] != 0)
        for k in a:
            if k not in summary:
                np.testing.assert_array_equal(b[k], a[k], err_msg=f"epoch {e}: {k}")
            elif evaluated:
                np.testing.assert_allclose(b[k], a[k], rtol=1e-6, atol=1e-5, err_msg=f"epoch {e}: {k}")
            else:
                np.testing.assert_array_equal(b[k], np.zeros(2), err_msg=f"epoch {e}: {k}")
    for x, y in zip(jax.tree.leaves(s1), jax.tree.leaves(s2)):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x))
