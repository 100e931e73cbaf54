"""One epoch's rollouts: its meta-test (Algorithm 2) and the next epoch's collection (Algorithm 1), side by side.

Evaluation after epoch e's training and collection for epoch e + 1 use the same parameters, and each is two
dependent phases: exploration then adaptation, prior episodes then posterior episodes. So both run as the two
passes of one `lax.scan`, each pass one vmap of the episode body over every episode of that phase:

    pass 1: collection prior episodes [D x P] | exploration episodes [T x E] | initial episodes 0 .. K - 1 | padding
    pass 2: collection posterior episodes [D x Q] | adaptation episodes [T]   | initial episodes K .. N I - 1 | padding

The initial episodes (`initial_slots` I > 0, only in `Trainer.init`) are the initial collection: I prior
episodes of every one of the N training tasks (flat index task * I + episode). They need nothing from another
pass, so they fill both passes, K of them in pass 1 and the rest in pass 2, K chosen to make the passes as
even as possible, and init's program holds one episode body too. Both passes have B = max(D P + T E + K,
D Q + T + N I - K) episodes. Each episode's `deterministic` and `auto_reset` flags are traced (evaluation:
deterministic, no reset; collection and initial: sampled, auto-reset), so the episode body, with the env step,
is compiled once. A pass's z_g mean and variance per episode come from the previous pass, which is the scan's
carry: every draw's prior rows and every test task's exploration episodes (zeros before pass 1, which uses the
prior everywhere). The initial episodes always use the prior N(0, I).

With eval_every > 1, `Trainer.rollout` runs these passes only on evaluation epochs: a `lax.cond` on the
(unbatched) epoch index chooses between them and the passes with no evaluation part (num_test 0, static
flags), so a non-evaluation epoch runs no evaluation episodes. The collection's keys are split the same in
both, so it collects the same rows whichever runs. With eval_every 1 there is no such `cond`.

Keys, per part, so that each part gives what it would give alone:
- collection (k_collect): (k_draw, k_passes) = split(k_collect); per pass split(k_passes, 2), per draw
  split(., D), per slot split(., max(P, Q)), and each slot's key splits into (context sample, episode) keys:
  the two-phase collection of one draw over max(P, Q) slots;
- evaluation (k_eval): per test task split(k_eval, T), per pass split(., 2), per episode split(., E);
- initial (k_initial): per training task split(k_initial, N), per episode split(., I), each used as the
  episode key as is.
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
from globex_jax.rollout import Agent, batched_as, episode_fn


@struct.dataclass
class Collected:
    """One epoch's collection, waiting to be written into the buffers."""

    draws: jax.Array  # [D] int32: the drawn training tasks, with replacement
    prior: Any  # Transition, leaves [D, P * H, ...]
    posterior: Any  # Transition, leaves [D, Q * H, ...]


def initial_split(D: int, P: int, Q: int, T: int, E: int, N: int, I: int) -> tuple[int, int]:
    """(initial episodes in pass 1, in pass 2): the N I initial episodes spread to even out the two passes."""
    first, second = D * P + T * E, D * Q + T
    k = min(max(-(-(second + N * I - first) // 2), 0), N * I)
    return k, N * I - k


def layout(D: int, P: int, Q: int, T: int, E: int, N: int = 0, I: int = 0):
    """Static episode layout of the two passes: (batch B, {name: int array [2, B]}).

    slot: the index into the pass's key table [D x n collection slots, T x E evaluation episodes, N x I
    initial episodes]; task: the index into [the D drawn tasks, the T test tasks, the N training tasks];
    zg: the row of [D x n collection slots, T test tasks, the prior] holding the episode's z_g distribution;
    is_eval: 1 for an evaluation episode. Padding repeats entry 0 of each table (the first collection slot, or
    with D = 0 the first evaluation episode) and is dropped.
    """
    n = max(P, Q)
    starts, counts = (D * P + T * E, D * Q + T), initial_split(D, P, Q, T, E, N, I)
    B = max(s + c for s, c in zip(starts, counts))
    out = {k: np.zeros((2, B), np.int32) for k in ("slot", "task", "zg", "is_eval")}
    for p, (c, per_task) in enumerate(((P, E), (Q, 1))):
        d, i = np.divmod(np.arange(D * c), c)
        t, j = np.divmod(np.arange(T * per_task), per_task)
        cols = slice(D * c, D * c + T * per_task)
        out["slot"][p, : D * c], out["slot"][p, cols] = d * n + i, D * n + t * E + j
        out["task"][p, : D * c], out["task"][p, cols] = d, D + t
        out["zg"][p, : D * c], out["zg"][p, cols] = d * n + i, D * n + t
        out["is_eval"][p, cols] = 1
    # The initial episodes, after the evaluation episodes: flat indices 0 .. K - 1 in pass 1, the rest in pass 2.
    for p, k in enumerate((np.arange(counts[0]), counts[0] + np.arange(counts[1]))):
        cols = slice(starts[p], starts[p] + len(k))
        out["slot"][p, cols], out["task"][p, cols], out["zg"][p, cols] = D * n + T * E + k, D + T + k // I, D * n + T
    return B, out


def make_passes(agent: Agent, tasks_per_epoch: int, prior_slots: int, posterior_slots: int, num_test: int,
                initial_slots: int = 0):
    """passes(params, train_tasks, test_tasks, k_collect, k_eval[, k_initial][, explore_belief=(mu, var)]) ->
    (Collected, per-test-task results[, initial rows]).

    The results are Algorithm 2's per test task; `make_evaluate` is this with tasks_per_epoch == 0, where
    Collected holds zero-size arrays and train_tasks and k_collect give nothing else. With num_test == 0 there
    is no evaluation part (and test_tasks and k_eval are ignored) and the results are None. Where all episodes
    are of one kind (no evaluation part, or nothing else), the episode flags are static. With
    initial_slots I > 0, passes takes k_initial too and also returns the initial collection: I prior
    episodes of every training task, rows [N, I * H, ...] (the episodes of a task one after another).
    explore_belief: the z_g distribution (mu, var), each [T, L], that each test task's exploration episodes
    sample from; None is the prior, Algorithm 2's reset (eval_belief=chain passes the previous test task's
    posterior, globex_jax/evaluate.py).
    """
    cfg, env = agent.cfg, agent.env
    D, P, Q, T, I = tasks_per_epoch, prior_slots, posterior_slots, num_test, initial_slots
    E, L, H = cfg.exploration_episodes, cfg.latent_dim, env.episode_length
    n = max(P, Q)
    episode = episode_fn(agent)
    O, A, C = env.obs_size, env.action_size, agent.nets.context_size

    def passes(params, train_tasks, test_tasks, k_collect, k_eval, k_initial=None, explore_belief=None):
        N = num_tasks(train_tasks) if I else 0
        B, lay = layout(D, P, Q, T, E, N, I)
        k_draw, k_passes = jax.random.split(k_collect)
        draws = jax.random.randint(k_draw, (D,), 0, num_tasks(train_tasks))
        # The task table [D drawn, T test, N training tasks] and the key table [2, D n + T E + N I, 2].
        tasks = [take_task(train_tasks, draws)] + [test_tasks] * bool(T) + [train_tasks] * bool(I)
        tasks = jax.tree.map(lambda *a: jnp.concatenate(a, 0), *tasks)
        # Collection keys [2, D, n, 2]: pass, draw, slot, (context sample, episode).
        slot_keys = jax.vmap(lambda k: jax.vmap(lambda kd: jax.random.split(kd, n))(jax.random.split(k, D)))(
            jax.random.split(k_passes, 2))
        coll_keys = jax.vmap(jax.vmap(jax.vmap(jax.random.split)))(slot_keys)
        ep_keys = [coll_keys[:, :, :, 1].reshape((2, D * n) + coll_keys.shape[4:])]  # no -1: D n may be 0
        if T:  # evaluation keys [2, T, E]: task, then pass, then episode
            eval_keys = jax.vmap(lambda kt: jax.vmap(lambda kp: jax.random.split(kp, E))(jax.random.split(kt)))(
                jax.random.split(k_eval, T))
            ep_keys.append(jnp.swapaxes(eval_keys, 0, 1).reshape(2, T * E, -1))
        if I:  # initial keys [N, I]: task, then episode (in both passes' tables: each uses its own share)
            init_keys = jax.vmap(lambda k: jax.random.split(k, I))(jax.random.split(k_initial, N)).reshape(N * I, -1)
            ep_keys.append(jnp.stack([init_keys, init_keys]))
        ep_keys = jnp.concatenate(ep_keys, 1)
        # Static flags where all episodes are of one kind: collection and initial only, or evaluation only.
        flags = (False, True) if not T else (True, False) if not (D or I) else None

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
                if explore_belief is not None:  # pass 1 explores from the given belief, not the prior
                    mu_t = jnp.where(phase == 0, explore_belief[0], mu_t)
                    var_t = jnp.where(phase == 0, explore_belief[1], var_t)
                mu, var = jnp.concatenate([mu, mu_t]), jnp.concatenate([var, var_t])
            mu, var = jnp.concatenate([mu, jnp.zeros((1, L))]), jnp.concatenate([var, jnp.ones((1, L))])  # the prior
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

        W = agent.nets.hidden_size
        # tied to the runs' key, so that under the vmap over runs the scan's body is batched once (batched_as)
        none = batched_as((empty_buffer(D, P * H, O, A, C, W).data, empty_buffer(T, E * H, O, A, C, W).data,
                           jnp.zeros((T, E * H))), k_collect)
        xs = (jnp.arange(2), coll_keys[:, :, :, 0], ep_keys, {k: jnp.asarray(v) for k, v in lay.items()})
        _, (eps, mus, vars_) = jax.lax.scan(run_pass, none, xs)
        collected = Collected(
            draws=draws,
            prior=jax.tree.map(lambda a: a[0, : D * P].reshape((D, P * H) + a.shape[3:]), eps.transitions),
            posterior=jax.tree.map(lambda a: a[1, : D * Q].reshape((D, Q * H) + a.shape[3:]), eps.transitions),
        )
        out = (collected, None)
        if T:
            explore = jax.tree.map(lambda a: a[0, D * P: D * P + T * E].reshape((T, E) + a.shape[2:]), eps)
            adapt = jax.tree.map(lambda a: a[1, D * Q: D * Q + T], eps)
            out = (collected, dict(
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
            ))
            if env.has_success:  # the success flag at the end of each adaptation episode [T]
                out[1]["adapt_success"] = adapt.success
        if I:  # pass 1's share then pass 2's: flat episode order, task-major
            (k1, k2), s1, s2 = initial_split(D, P, Q, T, E, N, I), D * P + T * E, D * Q + T
            out += (jax.tree.map(lambda a: jnp.concatenate([a[0, s1: s1 + k1], a[1, s2: s2 + k2]]).reshape(
                (N, I * H) + a.shape[3:]), eps.transitions),)
        return out

    return passes
