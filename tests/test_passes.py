"""The epoch's fused rollout: its evaluation part is Algorithm 2 alone, its collection part Algorithm 1's
two-phase collection alone, and the epoch program holds one episode body."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.base import num_tasks, take_task
from globex_jax import replay
from globex_jax.config import Hyper, make_config
from globex_jax.distributions import product_of_gaussians
from globex_jax.passes import layout
from globex_jax.replay import transition_context
from globex_jax.trainer import Trainer
from tests.test_replay import StopAtSeven


def reference_collection(tr, params, train_tasks, key):
    """The two-phase collection on its own, with the keys split as the fused rollout documents:
    (draws, prior rows [D, P * H], posterior rows [D, Q * H])."""
    cfg, s = tr.cfg, tr.sizes
    D, H, P, Q = cfg.tasks_per_epoch, s.H, s.prior_slots, s.posterior_slots
    n = max(P, Q)
    k_draw, k_passes = jax.random.split(key)
    draws = jax.random.randint(k_draw, (D,), 0, num_tasks(train_tasks))
    tasks = take_task(train_tasks, draws)
    prior_rows, out = None, []
    for phase, k in enumerate(jax.random.split(k_passes, 2)):
        def per_task(task, rows, key, phase=phase):
            def slot(i, k):
                k_ctx, k_ep = jax.random.split(k)
                if phase == 0:
                    mu, var = jnp.zeros(cfg.latent_dim), jnp.ones(cfg.latent_dim)
                else:
                    c = transition_context(replay.sample_rows(rows, k_ctx, cfg.context_batch), tr.use_next_obs)
                    mu, var = product_of_gaussians(*tr.nets.enc_g.apply(params["enc_g"], c))
                    first = cfg.first_posterior_from_prior & (i == 0)
                    mu, var = jnp.where(first, 0.0, mu), jnp.where(first, 1.0, var)
                return tr.train_episode(params, task, k_ep, mu, var).transitions

            eps = jax.vmap(slot)(jnp.arange(n), jax.random.split(key, n))
            return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), eps)

        rows = jax.vmap(per_task)(tasks, prior_rows if phase else jnp.zeros(D), jax.random.split(k, D))
        out.append(rows)
        prior_rows = jax.tree.map(lambda x: x[:, : P * H], rows)
    return draws, jax.tree.map(lambda x: x[:, : P * H], out[0]), jax.tree.map(lambda x: x[:, : Q * H], out[1])


def _close(a, b, what):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6, err_msg=what)


@pytest.mark.parametrize("algo,env_cls,steps", [
    ("globex", StopAtSeven, (40, 20)),  # episodes end every 7 steps: collection resets, evaluation masks
    ("pearl", None, (20, 40)),
])
def test_fused_rollout_parts_match_evaluation_and_collection_alone(algo, env_cls, steps):
    from envs.registry import make_env

    env = env_cls() if env_cls else make_env("point-robot")
    cfg = make_config("point-robot", algo, "tiny", dict(prior_steps=steps[0], posterior_steps=steps[1],
                                                         exploration_episodes=3),
                      episode_length=env.episode_length)
    tr = Trainer(cfg, env)
    params = tr.nets.init(jax.random.PRNGKey(0))
    train_tasks, test_tasks = env.task_banks(jax.random.PRNGKey(1), cfg.num_train_tasks, cfg.num_test_tasks)
    k_collect, k_eval = jax.random.PRNGKey(2), jax.random.PRNGKey(3)

    collected, results = jax.jit(tr.passes)(params, train_tasks, test_tasks, k_collect, k_eval)
    alone = jax.jit(tr.evaluate)(params, test_tasks, k_eval)
    assert set(results) == set(alone)
    for k in alone:
        assert jax.tree.map(jnp.shape, results[k]) == jax.tree.map(jnp.shape, alone[k]), k
        _close(results[k], alone[k], k)
    if env_cls:  # the evaluation episodes did stop at the termination: steps after it are masked
        assert float(np.asarray(alone["adapt_valid"]).sum(-1).max()) == 7.0

    draws, prior, posterior = jax.jit(lambda p, t, k: reference_collection(tr, p, t, k))(params, train_tasks,
                                                                                        k_collect)
    np.testing.assert_array_equal(collected.draws, draws)
    _close(collected.prior, prior, "prior rows")
    _close(collected.posterior, posterior, "posterior rows")
    only, none = jax.jit(tr.collect_only)(params, train_tasks, None, k_collect, None)
    assert none is None
    _close(only, collected, "collection without the evaluation episodes beside it")
    if env_cls:  # auto-reset inside the collection slots
        H = env.episode_length
        np.testing.assert_array_equal(np.asarray(collected.prior.is_first[0, :H]).nonzero()[0], [0, 7, 14])


def test_layout_covers_every_episode_once():
    D, P, Q, T, E = 3, 2, 4, 5, 2
    B, lay = layout(D, P, Q, T, E)
    assert B == max(D * P + T * E, D * Q + T)
    n = max(P, Q)
    for p, (c, per) in enumerate(((P, E), (Q, 1))):
        used = D * c + T * per
        assert list(lay["is_eval"][p, : D * c]) == [0] * (D * c) and list(lay["is_eval"][p, D * c: used]) == [1] * (T * per)
        assert len(set(lay["slot"][p, :used])) == used  # no key used twice in a pass
        np.testing.assert_array_equal(lay["task"][p, D * c: used], D + np.repeat(np.arange(T), per))
        np.testing.assert_array_equal(lay["slot"][p, : D * c], (np.arange(D)[:, None] * n + np.arange(c)).ravel())


def _scans(jaxpr, length):
    count = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            count += 1
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                if hasattr(sub, "jaxpr"):
                    count += _scans(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr, length)
                elif hasattr(sub, "eqns"):
                    count += _scans(sub, length)
    return count


def test_epoch_program_holds_one_episode_body(tiny):
    t, H = tiny.trainer, tiny.env.episode_length
    assert H not in (tiny.cfg.grad_steps_per_epoch, tiny.cfg.tasks_per_epoch, 2)
    jaxpr = jax.make_jaxpr(t.epoch)(tiny.state, Hyper.from_config(tiny.cfg), jnp.int32(0))
    assert _scans(jaxpr.jaxpr, H) == 1
