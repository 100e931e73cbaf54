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
from globex_jax.replay import empty_buffer, transition_context
from globex_jax.rollout import Agent, make_episode_fn


def make_evaluate(agent: Agent):
    """evaluate(params, test_tasks, key) -> dict of per-task results (leading axis: test task)."""
    cfg = agent.cfg
    episode = make_episode_fn(agent, deterministic=True, auto_reset=False)
    E, L, H = cfg.exploration_episodes, cfg.latent_dim, agent.env.episode_length

    def one_task(params, task, key):
        # Exploration and adaptation are two passes of one scan over the same E episode slots, so
        # the episode body (the env step) is compiled once, not twice. The carry is the previous
        # pass's episodes: none valid before the first pass, so its z_g posterior is the N(0, I)
        # prior; the second pass takes the posterior of the exploration data and keeps slot 0 as
        # the adaptation episode (slots 1..E-1 of that pass are computed and dropped).
        def run_pass(explored, k):
            transitions, valid = explored
            ctx = transition_context(transitions, agent.use_next_obs).reshape(E * H, -1)
            mu, var = product_of_gaussians(*agent.nets.enc_g.apply(params["enc_g"], ctx), mask=valid.reshape(-1))
            eps = jax.vmap(lambda kk: episode(params, task, kk, mu, var))(jax.random.split(k, E))
            return (eps.transitions, eps.valid), (eps, mu, var)

        env = agent.env
        none = (empty_buffer(E, H, env.obs_size, env.action_size, agent.nets.context_size).data, jnp.zeros((E, H)))
        _, (passes, mus, vars_) = jax.lax.scan(run_pass, none, jax.random.split(key, 2))
        explore = jax.tree.map(lambda x: x[0], passes)
        adapt = jax.tree.map(lambda x: x[1, 0], passes)
        prior_mu, prior_var, post_mu, post_var = mus[0], vars_[0], mus[1], vars_[1]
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
