"""Meta-test, Algorithm 2 (SPEC section 4).

For each test task the belief starts at the prior; `exploration_episodes`
episodes run side by side with z_g from the prior; z_g's posterior is inferred
from all of their (unmasked) transitions; one adaptation episode follows.
Actions are deterministic (tanh of the mean); z_g and z_l are still sampled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import take_task
from globex_jax.distributions import product_of_gaussians
from globex_jax.replay import transition_context
from globex_jax.rollout import Agent, make_episode_fn


def make_evaluate(agent: Agent):
    """evaluate(params, test_tasks, key) -> dict of per-task results (leading axis: test task)."""
    cfg = agent.cfg
    episode = make_episode_fn(agent, deterministic=True, auto_reset=False)
    E, L = cfg.exploration_episodes, cfg.latent_dim

    def one_task(params, task, key):
        k_explore, k_adapt = jax.random.split(key)
        prior_mu, prior_var = jnp.zeros((L,)), jnp.ones((L,))
        explore = jax.vmap(lambda k: episode(params, task, k, prior_mu, prior_var))(jax.random.split(k_explore, E))
        ctx = transition_context(explore.transitions, agent.use_next_obs).reshape(E * agent.env.episode_length, -1)
        mu_n, var_n = agent.nets.enc_g.apply(params["enc_g"], ctx)
        post_mu, post_var = product_of_gaussians(mu_n, var_n, mask=explore.valid.reshape(-1))
        adapt = episode(params, task, k_adapt, post_mu, post_var)
        return dict(
            adapt_return=adapt.episode_return,
            explore_return=explore.episode_return,  # [E]
            explore_zg_mu=jnp.broadcast_to(prior_mu, (E, L)),
            explore_zg_var=jnp.broadcast_to(prior_var, (E, L)),
            adapt_zg_mu=post_mu,
            adapt_zg_var=post_var,
            explore_transitions=explore.transitions,  # leaves [E, H, ...]
            adapt_transitions=adapt.transitions,
            explore_position=explore.position,  # [E, H, 2]
            explore_valid=explore.valid,
            adapt_position=adapt.position,  # [H, 2]
            adapt_valid=adapt.valid,
        )

    def evaluate(params, tasks, key):
        n = jax.tree.leaves(tasks)[0].shape[0]
        keys = jax.random.split(key, n)
        return jax.vmap(lambda i, k: one_task(params, take_task(tasks, i), k))(jnp.arange(n), keys)

    return evaluate


def summarize(results) -> dict:
    """Scalar metrics of SPEC section 7 from evaluate()'s per-task results."""
    return dict(
        adapt_return=jnp.mean(results["adapt_return"]),
        adapt_return_std=jnp.std(results["adapt_return"]),
        explore_return=jnp.mean(results["explore_return"]),
    )
