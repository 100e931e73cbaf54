"""Meta-test, Algorithm 2 (SPEC section 4), on its own.

For each test task the belief starts at the prior; `exploration_episodes`
episodes run side by side with z_g from the prior; z_g's posterior is inferred
from all of their (unmasked) transitions; one adaptation episode follows.
Actions are deterministic (tanh of the mean); z_g and z_l are still sampled.

Algorithm 2 is written once, as the evaluation part of the epoch's fused rollout
(globex_jax/passes.py); here that rollout runs with no collection part.
"""

from __future__ import annotations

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


def summarize(results) -> dict:
    """Scalar metrics of SPEC section 7 from evaluate()'s per-task results."""
    return dict(
        adapt_return=jnp.mean(results["adapt_return"]),
        adapt_return_std=jnp.std(results["adapt_return"]),
        explore_return=jnp.mean(results["explore_return"]),
    )
