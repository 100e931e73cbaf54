"""One epoch's rollouts: its meta-test (Algorithm 2) and the next epoch's collection (Algorithm 1), side by side.

Evaluation after epoch e's training and collection for epoch e + 1 use the same parameters, and each is two
dependent phases: exploration then adaptation, prior episodes then posterior episodes. So both run as the two
passes of one `lax.scan`, each pass one vmap of the episode body over every episode of that phase:

    pass 1: collection prior episodes [D x P] | exploration episodes [T x E] | padding
    pass 2: collection posterior episodes [D x Q] | adaptation episodes [T]   | padding

Both passes have B = max(D P + T E, D Q + T) episodes. Each episode's `deterministic` and `auto_reset` flags
are traced (evaluation: deterministic, no reset; collection: sampled, auto-reset), so the episode body, with the
env step, is compiled once. A pass's z_g mean and variance per episode come from the previous pass, which is
the scan's carry: every draw's prior rows and every test task's exploration episodes (zeros before pass 1,
which uses the prior everywhere).

The keys are derived as `make_evaluate` derives them for the evaluation part, and as the two-pass collection
of one draw over max(P, Q) slots does for the collection part, so each part gives what it would give alone.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.base import num_tasks, take_task
from globex_jax import replay
from globex_jax.distributions import product_of_gaussians
from globex_jax.replay import empty_buffer, transition_context
from globex_jax.rollout import Agent, episode_fn


@struct.dataclass
class Collected:
    """One epoch's collection, waiting to be written into the buffers."""

    draws: jax.Array  # [D] int32: the drawn training tasks, with replacement
    prior: Any  # Transition, leaves [D, P * H, ...]
    posterior: Any  # Transition, leaves [D, Q * H, ...]


def layout(D: int, P: int, Q: int, T: int, E: int):
    """Static episode layout of the two passes: (batch B, {name: int array [2, B]}).

    slot: the index into the pass's z_g / key table (collection slots first, then evaluation episodes);
    task: the index into [the D drawn tasks, the T test tasks]; zg: the row of [D x n collection slots, T test
    tasks] holding the episode's z_g distribution; is_eval: 1 for an evaluation episode. Padding repeats the
    first collection slot and is dropped.
    """
    n = max(P, Q)
    B = max(D * P + T * E, D * Q + T)
    out = {k: np.zeros((2, B), np.int32) for k in ("slot", "task", "zg", "is_eval")}
    for p, (c, per_task) in enumerate(((P, E), (Q, 1))):
        d, i = np.divmod(np.arange(D * c), c)
        t, j = np.divmod(np.arange(T * per_task), per_task)
        cols = slice(D * c, D * c + T * per_task)
        out["slot"][p, : D * c], out["slot"][p, cols] = d * n + i, D * n + t * E + j
        out["task"][p, : D * c], out["task"][p, cols] = d, D + t
        out["zg"][p, : D * c], out["zg"][p, cols] = d * n + i, D * n + t
        out["is_eval"][p, cols] = 1
    return B, out


def make_passes(agent: Agent, tasks_per_epoch: int, prior_slots: int, posterior_slots: int, num_test: int):
    """passes(params, train_tasks, test_tasks, k_collect, k_eval) -> (Collected, per-test-task results).

    The results have make_evaluate's keys and shapes; with num_test == 0 there is no evaluation part (and
    test_tasks and k_eval are ignored), the results are None and the episode flags are static.
    """
    cfg, env = agent.cfg, agent.env
    D, P, Q, T = tasks_per_epoch, prior_slots, posterior_slots, num_test
    E, L, H = cfg.exploration_episodes, cfg.latent_dim, env.episode_length
    n = max(P, Q)
    B, lay = layout(D, P, Q, T, E)
    episode = episode_fn(agent)
    O, A, C = env.obs_size, env.action_size, agent.nets.context_size

    def passes(params, train_tasks, test_tasks, k_collect, k_eval):
        k_draw, k_passes = jax.random.split(k_collect)
        draws = jax.random.randint(k_draw, (D,), 0, num_tasks(train_tasks))
        tasks = take_task(train_tasks, draws)
        if T:
            tasks = jax.tree.map(lambda a, b: jnp.concatenate([a, b], 0), tasks, test_tasks)
        # Collection keys [2, D, n, 2]: pass, draw, slot, (context sample, episode).
        slot_keys = jax.vmap(lambda k: jax.vmap(lambda kd: jax.random.split(kd, n))(jax.random.split(k, D)))(
            jax.random.split(k_passes, 2))
        coll_keys = jax.vmap(jax.vmap(jax.vmap(jax.random.split)))(slot_keys)
        ep_keys = coll_keys[:, :, :, 1].reshape(2, D * n, -1)
        if T:  # evaluation keys [2, T, E] as make_evaluate splits them: task, then pass, then episode
            eval_keys = jax.vmap(lambda kt: jax.vmap(lambda kp: jax.random.split(kp, E))(jax.random.split(kt)))(
                jax.random.split(k_eval, T))
            ep_keys = jnp.concatenate([ep_keys, jnp.swapaxes(eval_keys, 0, 1).reshape(2, T * E, -1)], 1)
        flags = (False, True) if not T else None

        def run_pass(carry, x):
            prior_rows, explored, explored_valid = carry
            phase, ctx_keys, keys, lay_p = x

            def draw_zg(rows, ks):  # [n, L]: z_g of each collection slot of one draw
                def slot(i, k):
                    c = transition_context(replay.sample_rows(rows, k, cfg.context_batch), agent.use_next_obs)
                    mu, var = product_of_gaussians(*agent.nets.enc_g.apply(params["enc_g"], c))
                    from_prior = (phase == 0) | (cfg.first_posterior_from_prior & (i == 0))
                    return jnp.where(from_prior, 0.0, mu), jnp.where(from_prior, 1.0, var)

                return jax.vmap(slot)(jnp.arange(n), ks)

            mu, var = (x.reshape(D * n, L) for x in jax.vmap(draw_zg)(prior_rows, ctx_keys))
            if T:  # z_g of each test task: the posterior of its exploration data (the prior before pass 1)
                ctx = transition_context(explored, agent.use_next_obs)
                mu_t, var_t = product_of_gaussians(*agent.nets.enc_g.apply(params["enc_g"], ctx), mask=explored_valid)
                mu, var = jnp.concatenate([mu, mu_t]), jnp.concatenate([var, var_t])
            mu, var = mu[lay_p["zg"]], var[lay_p["zg"]]
            batch_tasks = take_task(tasks, lay_p["task"])
            keys_p = keys[lay_p["slot"]]
            if flags:
                eps = jax.vmap(lambda tk, k, m, v: episode(params, tk, k, m, v, *flags))(batch_tasks, keys_p, mu, var)
            else:
                is_eval = lay_p["is_eval"] > 0
                eps = jax.vmap(lambda tk, k, m, v, e: episode(params, tk, k, m, v, e, jnp.logical_not(e)))(
                    batch_tasks, keys_p, mu, var, is_eval)
            # The carry for pass 2 (pass 2's own carry out is unused): pass 1's prior rows and exploration.
            new_prior = jax.tree.map(lambda a: a[: D * P].reshape((D, P * H) + a.shape[2:]), eps.transitions)
            span = slice(D * P, D * P + T * E)
            new_explored = jax.tree.map(lambda a: a[span].reshape((T, E * H) + a.shape[2:]), eps.transitions)
            new_valid = eps.valid[span].reshape(T, E * H)
            return (new_prior, new_explored, new_valid), (eps, mu, var)

        none = (empty_buffer(D, P * H, O, A, C).data, empty_buffer(T, E * H, O, A, C).data, jnp.zeros((T, E * H)))
        xs = (jnp.arange(2), coll_keys[:, :, :, 0], ep_keys, {k: jnp.asarray(v) for k, v in lay.items()})
        _, (eps, mus, vars_) = jax.lax.scan(run_pass, none, xs)
        collected = Collected(
            draws=draws,
            prior=jax.tree.map(lambda a: a[0, : D * P].reshape((D, P * H) + a.shape[3:]), eps.transitions),
            posterior=jax.tree.map(lambda a: a[1, : D * Q].reshape((D, Q * H) + a.shape[3:]), eps.transitions),
        )
        if not T:
            return collected, None
        explore = jax.tree.map(lambda a: a[0, D * P: D * P + T * E].reshape((T, E) + a.shape[2:]), eps)
        adapt = jax.tree.map(lambda a: a[1, D * Q: D * Q + T], eps)
        results = dict(
            adapt_return=adapt.episode_return,
            explore_return=explore.episode_return,  # [T, E]
            explore_zg_mu=mus[0, D * P: D * P + T * E].reshape(T, E, L),
            explore_zg_var=vars_[0, D * P: D * P + T * E].reshape(T, E, L),
            adapt_zg_mu=mus[1, D * Q: D * Q + T],
            adapt_zg_var=vars_[1, D * Q: D * Q + T],
            explore_transitions=explore.transitions,  # leaves [T, E, H, ...]
            adapt_transitions=adapt.transitions,
            explore_position=explore.position,
            explore_valid=explore.valid,
            adapt_position=adapt.position,
            adapt_valid=adapt.valid,
        )
        return collected, results

    return passes
