"""Meta-test, Algorithm 2 (SPEC section 4), on its own, under both belief protocols.

For each test task `exploration_episodes` episodes run side by side with z_g
sampled from the belief; z_g's posterior is inferred from all of their
(unmasked) transitions; one adaptation episode follows. Actions are
deterministic (tanh of the mean); z_g and z_l are still sampled.
- eval_belief=reset (`make_evaluate`): the belief is the prior for every test
  task, so the test tasks are independent and run side by side.
- eval_belief=chain (`make_chained_evaluate`): the authors' code reset the belief
  once, so the test tasks run in their fixed order and each explores from the
  previous test task's posterior (the first from the prior).

Algorithm 2 is written once, as the evaluation part of the epoch's fused rollout
(globex_jax/passes.py); here that rollout runs with no collection part.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import num_tasks
from globex_jax.passes import make_passes
from globex_jax.rollout import Agent


def make_evaluate(agent: Agent):
    """evaluate(params, test_tasks, key) -> dict of per-task results (leading axis: test task)."""

    def evaluate(params, tasks, key):
        passes = make_passes(agent, 0, 0, 0, num_tasks(tasks))
        # With no collection part (D = 0) its task bank and key give only zero-size draws, so the test tasks
        # and the key stand in for them; the evaluation keys are split from `key` as before.
        return passes(params, tasks, tasks, key, key)[1]

    return evaluate


def make_chained_evaluate(agent: Agent):
    """chained(params, test_tasks, key) -> evaluate()'s per-task results, under eval_belief=chain.

    Each test task depends on the previous one's posterior, so this is a lax.scan over the test tasks in bank
    order (T times the sequential env steps of `evaluate`), each step the evaluation passes of one task with
    the carried belief as its exploration's z_g distribution. Keys: per test task split(key, T), then as the
    passes split them for one task.
    """
    passes = make_passes(agent, 0, 0, 0, 1)
    L = agent.cfg.latent_dim
    one = lambda a: a[None]  # a task axis of length 1

    def chained(params, tasks, key):
        def step(belief, x):
            task, k = jax.tree.map(one, x[0]), x[1]
            res = passes(params, task, task, k, k, explore_belief=jax.tree.map(one, belief))[1]
            res = jax.tree.map(lambda a: a[0], res)
            return (res["adapt_zg_mu"], res["adapt_zg_var"]), res

        prior = (jnp.zeros(L), jnp.ones(L))
        return jax.lax.scan(step, prior, (tasks, jax.random.split(key, num_tasks(tasks))))[1]

    return chained


def summarize(results, suffix: str = "") -> dict:
    """Scalar metrics of SPEC section 7 from evaluate()'s (or chained()'s) per-task results, keys + suffix.

    success_rate (envs with a success flag only): the flag at the end of the adaptation episode, averaged over
    the test tasks.
    """
    out = {
        f"adapt_return{suffix}": jnp.mean(results["adapt_return"]),
        f"adapt_return_std{suffix}": jnp.std(results["adapt_return"]),
        f"explore_return{suffix}": jnp.mean(results["explore_return"]),
    }
    if "adapt_success" in results:
        out[f"success_rate{suffix}"] = jnp.mean(results["adapt_success"].astype(jnp.float32))
    return out


def summary_keys(env, suffix: str = "") -> tuple[str, ...]:
    """The keys `summarize` gives for `env`'s results."""
    keys = ("adapt_return", "adapt_return_std", "explore_return") + ("success_rate",) * env.has_success
    return tuple(k + suffix for k in keys)
