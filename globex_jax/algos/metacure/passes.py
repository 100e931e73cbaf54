"""An epoch's rollouts for the MetaCURE family: the next epoch's collection beside this epoch's meta-test, and
init's initial collection beside epoch 0's (SPEC_METACURE sections 4-5).

Each is two passes, each one vmap of one lane body over every lane of that pass:

    pass 1 (pi_e meta-episodes, E x H steps): collection D x X | meta-test exploration T | initial N x X0 (init)
    pass 2 (pi episodes, H steps):            collection D x S | meta-test adaptation T  | initial N x I (init)

with X = 2 explore_meta_episodes (both of a pair run from an empty context, as in MetaCURE's code), and per
draw S = P + Q + R pi slots: P with z from the prior, Q (posterior_steps) and R (extra_rl_steps) with z from the
posterior of a context sequence sampled from the draw's task's encoder buffer, the first slot of each of Q and R
from the prior (first_posterior_from_prior, as MetaCURE's clear_z before each phase). A collection's pi lanes
need no pi_e lane of theirs, so only an adaptation lane waits for pass 1 (its z from its exploration's belief).
Init writes the initial pi_e paths into the encoder buffer between its passes, so that epoch 0's posteriors
sample from them, as every later epoch's sample from the buffer as the previous epoch left it.

Keys: collection (k_collect) splits into (draws, pass-1 lanes, pass-2 lanes, context samples), evaluation (k_eval)
into (pass 1, pass 2), each then one key per lane; so each part gives what it would give alone.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.base import num_tasks, take_task
from globex_jax import replay
from globex_jax.algos.metacure.rollout import exploit_lane_fn, explore_lane_fn
from globex_jax.config import slots
from globex_jax.evaluate import summarize as core_summarize
from globex_jax.evaluate import summary_keys as core_summary_keys


@struct.dataclass
class Collected:
    """One epoch's collection, waiting to be written into the buffers."""

    draws: jax.Array  # [D] int32: the drawn training tasks, with replacement
    explore: Any  # Transition, leaves [D, X, E * H, ...]: pi_e's paths (RL and encoder buffers)
    exploit: Any  # Transition, leaves [D, S * H, ...]: pi's rows (RL buffer)


class Sizes(NamedTuple):
    H: int
    E: int  # episodes per pi_e meta-episode (exploration_episodes)
    X: int  # pi_e meta-episodes per draw
    X0: int  # initial pi_e meta-episodes per training task
    P: int
    Q: int
    R: int
    I: int  # initial pi slots per training task (prior)
    rl_capacity: int
    path_capacity: int
    n_paths: int  # stored paths a context sequence of context_batch rows is cut from


def sizes_for(cfg, env) -> Sizes:
    H, E = env.episode_length, cfg.exploration_episodes
    X, X0 = 2 * cfg.explore_meta_episodes, cfg.explore_init_meta_episodes
    P, Q, R, I = (slots(n, H) for n in (cfg.prior_steps, cfg.posterior_steps, cfg.extra_rl_steps, cfg.initial_steps))
    D, n = cfg.tasks_per_epoch, cfg.num_train_tasks
    rl_cap = replay.rl_capacity((X0 * E + I) * H, (X * E + P + Q + R) * H, cfg.epochs, D, n)
    path_cap = replay.rl_capacity(X0, X, cfg.epochs, D, n)
    return Sizes(H, E, X, X0, P, Q, R, I, rl_cap, path_cap, math.ceil(cfg.context_batch / (E * H)))


def empty_path_buffer(num_tasks: int, capacity: int, path_length: int, like) -> replay.Buffer:
    """A ring of whole stored paths per task: leaves [task, capacity, path_length, ...], shaped as `like` (a
    Transition of one row); replay's insert, fill and sample work on it path by path."""
    data = jax.tree.map(lambda x: jnp.zeros((num_tasks, capacity, path_length) + x.shape, jnp.float32), like)
    return replay.Buffer(data=data, count=jnp.zeros((num_tasks,), jnp.int32))


def sample_paths(enc: replay.Buffer, key, tasks, n_paths: int):
    """MetaCURE's random_sequence: per task [M], n_paths stored paths uniformly with replacement, one after
    another -> leaves [M, n_paths * path_length, ...]; a context sequence is its first rows."""
    rows = replay.sample(enc, key, tasks, n_paths)
    return jax.tree.map(lambda x: x.reshape((x.shape[0], x.shape[1] * x.shape[2]) + x.shape[3:]), rows)


def _cat(trees):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *trees)


def _split(tree, sizes):
    ends = np.cumsum(sizes)
    return [jax.tree.map(lambda x, a=int(e - n), b=int(e): x[a:b], tree) for n, e in zip(sizes, ends)]


class Rollouts:
    def __init__(self, cfg, env, model, nets, sizes: Sizes):
        self.cfg, self.env, self.model, self.s = cfg, env, model, sizes
        self.explore_lane = explore_lane_fn(cfg, env, model, nets)
        self.exploit_lane = exploit_lane_fn(cfg, env, model, nets)
        s = sizes
        self.S = s.P + s.Q + s.R
        first = cfg.first_posterior_from_prior
        phase = lambda n: [first] + [False] * (n - 1) if n else []  # noqa: E731
        self.from_prior = np.array([True] * s.P + phase(s.Q) + phase(s.R))
        self.posterior_slots = np.flatnonzero(~self.from_prior)

    # ------------------------------------------------------------------ the passes
    def _run(self, lane, params, groups):
        """groups: [(tasks, keys, *per-lane args, deterministic: bool)], each with a leading lane axis ->
        one vmap over all their lanes, split back per group (empty groups give None)."""
        live = [g for g in groups if jax.tree.leaves(g[1])[0].shape[0]]
        if not live:
            return [None] * len(groups)
        flags = [g[-1] for g in live]
        sizes = [g[1].shape[0] for g in live]
        args = [_cat([g[i] for g in live]) for i in range(len(live[0]) - 1)]
        if all(f == flags[0] for f in flags):
            out = jax.vmap(lambda *a: lane(params, *a, flags[0]))(*args)
        else:
            det = jnp.asarray(np.concatenate([np.full(n, f) for n, f in zip(sizes, flags)]))
            out = jax.vmap(lambda *a: lane(params, *a))(*args, det)
        parts = iter(_split(out, sizes))
        return [next(parts) if jax.tree.leaves(g[1])[0].shape[0] else None for g in groups]

    def _pi_beliefs(self, params, enc, draws, key):
        """(mu, var) [D * S, L] of each collection pi slot: the prior, or the posterior of a context sequence
        from the encoder buffer of the slot's task."""
        D, S, L = draws.shape[0], self.S, self.cfg.latent_dim
        mu, var = jnp.zeros((D, S, L)), jnp.ones((D, S, L))
        post = self.posterior_slots
        if len(post):
            tasks = jnp.repeat(draws, len(post))
            paths = sample_paths(enc, key, tasks, self.s.n_paths)
            m, v = jax.vmap(self.model.context_posterior, in_axes=(None, 0))(params, paths)
            mu = mu.at[:, post].set(m.reshape(D, len(post), L))
            var = var.at[:, post].set(v.reshape(D, len(post), L))
        return mu.reshape(D * S, L), var.reshape(D * S, L)

    def _collection(self, train_tasks, k_collect):
        """The collection's draws, its pass-1 group and (its pass-2 keys, its context key)."""
        D, X = self.cfg.tasks_per_epoch, self.s.X
        k_draw, k_explore, k_exploit, k_ctx = jax.random.split(k_collect, 4)
        draws = jax.random.randint(k_draw, (D,), 0, num_tasks(train_tasks))
        group = (take_task(train_tasks, jnp.repeat(draws, X)), jax.random.split(k_explore, D * X), False)
        return draws, group, (k_exploit, k_ctx)

    def _collection_pi(self, params, train_tasks, enc, draws, keys):
        mu, var = self._pi_beliefs(params, enc, draws, keys[1])
        D = draws.shape[0]
        return (take_task(train_tasks, jnp.repeat(draws, self.S)), jax.random.split(keys[0], D * self.S), mu, var,
                False)

    def _collected(self, draws, explore, exploit) -> Collected:
        D, s = draws.shape[0], self.s
        return Collected(
            draws=draws,
            explore=jax.tree.map(lambda x: x.reshape((D, s.X) + x.shape[1:]), explore.transitions),
            exploit=jax.tree.map(lambda x: x.reshape((D, self.S * s.H) + x.shape[2:]), exploit.transitions))

    def rollout(self, params, train_tasks, test_tasks, enc, k_collect, k_eval, evaluate: bool):
        """The next epoch's collection (pi's posteriors from `enc`), and with `evaluate` the meta-test of the
        test tasks. Returns (Collected, per-test-task results or None)."""
        draws, group1, keys2 = self._collection(train_tasks, k_collect)
        k1, k2 = jax.random.split(k_eval)
        T = num_tasks(test_tasks)
        eval1 = [(test_tasks, jax.random.split(k1, T), True)] if evaluate else []
        ex = self._run(self.explore_lane, params, [group1] + eval1)
        group2 = self._collection_pi(params, train_tasks, enc, draws, keys2)
        eval2 = [(test_tasks, jax.random.split(k2, T), ex[1].post_mu, ex[1].post_var, True)] if evaluate else []
        ep = self._run(self.exploit_lane, params, [group2] + eval2)
        return self._collected(draws, ex[0], ep[0]), (self.results(ex[1], ep[1]) if evaluate else None)

    def evaluate(self, params, test_tasks, k_eval):
        """The meta-test alone (as `rollout` runs it, from the same evaluation key): per-test-task results."""
        k1, k2 = jax.random.split(k_eval)
        T = num_tasks(test_tasks)
        (ex,) = self._run(self.explore_lane, params, [(test_tasks, jax.random.split(k1, T), True)])
        (ep,) = self._run(self.exploit_lane, params,
                          [(test_tasks, jax.random.split(k2, T), ex.post_mu, ex.post_var, True)])
        return self.results(ex, ep)

    def initial(self, params, train_tasks, enc, k_initial, k_collect):
        """The initial collection (every training task: X0 pi_e meta-episodes, then I pi episodes with prior z)
        beside epoch 0's collection. Returns (epoch 0's Collected, the encoder buffer with the initial paths,
        the initial RL rows [N, (X0 E + I) H])."""
        s, N = self.s, num_tasks(train_tasks)
        k1, k2 = jax.random.split(k_initial)
        draws, group1, keys2 = self._collection(train_tasks, k_collect)
        init1 = (take_task(train_tasks, jnp.repeat(jnp.arange(N), s.X0)), jax.random.split(k1, N * s.X0), False)
        ex_init, ex = self._run(self.explore_lane, params, [init1, group1])
        paths = jax.tree.map(lambda x: x.reshape((N, s.X0) + x.shape[1:]), ex_init.transitions)
        enc = replay.fill(enc, paths)
        L = self.cfg.latent_dim
        prior = (jnp.zeros((N * s.I, L)), jnp.ones((N * s.I, L)))
        init2 = (take_task(train_tasks, jnp.repeat(jnp.arange(N), s.I)), jax.random.split(k2, N * s.I), *prior, False)
        ep_init, ep = self._run(self.exploit_lane, params,
                                [init2, self._collection_pi(params, train_tasks, enc, draws, keys2)])
        rows = [jax.tree.map(lambda x: x.reshape((N, s.X0 * s.E * s.H) + x.shape[3:]), paths)]
        if ep_init is not None:
            rows.append(jax.tree.map(lambda x: x.reshape((N, s.I * s.H) + x.shape[2:]), ep_init.transitions))
        rl_rows = jax.tree.map(lambda *xs: jnp.concatenate(xs, 1), *rows)
        return self._collected(draws, ex, ep), enc, rl_rows

    # ------------------------------------------------------------------ results
    def results(self, ex, ep) -> dict:
        """Per-test-task results: returns (adaptation, exploration episodes, and all episodes' mean as
        MetaCURE's AverageReturn_all_test_tasks), pi's belief, and the episodes for plots."""
        s = self.s
        T = ep.episode_return.shape[0]
        per_episode = lambda x: x.reshape((T, s.E, s.H) + x.shape[2:])  # noqa: E731
        return dict(
            adapt_return=ep.episode_return,
            explore_return=ex.episode_return,  # [T, E]
            all_episode_return=(jnp.sum(ex.episode_return, -1) + ep.episode_return) / (s.E + 1),
            adapt_zg_mu=ex.post_mu,
            adapt_zg_var=ex.post_var,
            explore_belief=per_episode(ex.belief),
            explore_transitions=jax.tree.map(per_episode, ex.transitions),
            adapt_transitions=ep.transitions,
            explore_position=ex.position,
            explore_valid=jnp.ones((T, s.E, s.H)),
            adapt_position=ep.position,
            adapt_valid=jnp.ones((T, s.H)),
        ) | ({} if ep.success is None else dict(adapt_success=ep.success))


def summarize(results) -> dict:
    """The evaluation's scalar metrics: SPEC section 7's (success_rate where the env has a success flag) and
    all_episode_return."""
    return dict(core_summarize(results), all_episode_return=jnp.mean(results["all_episode_return"]))


def summary_keys(env) -> tuple[str, ...]:
    """The keys `summarize` gives for `env`'s results."""
    return core_summary_keys(env) + ("all_episode_return",)
