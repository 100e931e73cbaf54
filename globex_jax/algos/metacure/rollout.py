"""The MetaCURE family's two kinds of rollout lane, each written once and vmapped (SPEC_METACURE sections 2, 4, 5).

- An exploration lane is one pi_e meta-episode: `exploration_episodes` episodes of H steps of one task, whose
  context (the context model's online state) is emptied at its start and accumulates across its episodes. Before
  an action pi_e's belief is recomputed on the whole prefix at every episode start and every `belief_every`
  steps (`belief_every_eval` in a deterministic lane), counting steps over the meta-episode.
- An exploitation lane is one pi episode of H steps, its z drawn once from a given (mu, var) (GLOBEX-MetaCURE:
  z_g, with z_l resampled after every step).

The environments run here never terminate (config validation refuses others), so a lane has no early end.
Training lanes sample actions; evaluation lanes act with tanh of the mean. `deterministic` is a Python bool (the
program is specialised to it) or a traced bool [] (both actions computed, one kept), so that collection and
evaluation lanes run side by side in one vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from globex_jax.distributions import tanh_gaussian_sample
from globex_jax.replay import Transition


@struct.dataclass
class ExploreLane:
    transitions: Transition  # leaves [E * H, ...]: the stored path, episodes one after another
    belief: jax.Array  # [E * H, belief_size]: pi_e's input at each step
    position: jax.Array  # [E, H, 2]
    episode_return: jax.Array  # [E]
    post_mu: jax.Array  # [L]: the belief pi's z is drawn from after the meta-episode
    post_var: jax.Array


@struct.dataclass
class ExploitLane:
    transitions: Transition  # leaves [H, ...]
    position: jax.Array  # [H, 2]
    episode_return: jax.Array  # []
    success: jax.Array | None = None  # [] bool: the env's success flag at the last step (None without one)


def act(nets, policy_params, key, obs, latent, deterministic):
    mean, log_std = nets.policy.apply(policy_params, jnp.concatenate([obs, latent], -1))
    if deterministic is True:
        return jnp.tanh(mean)
    sampled = tanh_gaussian_sample(key, mean, log_std)[0]
    if deterministic is False:
        return sampled
    return jnp.where(deterministic, jnp.tanh(mean), sampled)


def _transition(model, state, action, nxt, prev, t):
    return Transition(obs=state.obs, action=action, reward=nxt.reward, next_obs=nxt.obs,
                      terminal=nxt.terminated.astype(jnp.float32), prev_context=prev,
                      is_first=(t == 0).astype(jnp.float32))


def explore_lane_fn(cfg, env, model, nets):
    """lane(params, task, key, deterministic) -> ExploreLane, for one unbatched task."""
    H, E = env.episode_length, cfg.exploration_episodes
    every, every_eval = cfg.belief_every, cfg.belief_every_eval

    def lane(params, task, key, deterministic):
        if every == every_eval or isinstance(deterministic, bool):
            period = every_eval if deterministic is True else every
        else:  # a lane's period is traced: the refresh test is per lane, so both beliefs are computed
            period = jnp.where(deterministic, every_eval, every)

        def episode(ctx, xs):
            e, k = xs
            k_reset, k_steps = jax.random.split(k)
            state = env.reset(k_reset, task)
            ctx = model.online_reset(params, ctx, state.obs)

            def step(carry, xs):
                state, ctx, belief, prev = carry
                t, ks = xs
                if isinstance(period, int) and period == 1:
                    belief = model.online_belief(params, ctx)
                else:
                    refresh = (t == 0) | ((e * H + t) % period == 0)
                    if isinstance(period, int):  # the scan's step index is unbatched: a real branch
                        belief = jax.lax.cond(refresh, lambda: model.online_belief(params, ctx), lambda: belief)
                    else:
                        belief = jnp.where(refresh, model.online_belief(params, ctx), belief)
                action = act(nets, params["policy_e"], ks, state.obs, belief, deterministic)
                nxt = env.step(state, action, task)
                tr = _transition(model, state, action, nxt, prev, t)
                ctx = model.online_push(params, ctx, state.obs, action, nxt.reward, nxt.obs)
                prev = model.prev_context(state.obs, action, nxt.reward, nxt.obs)
                return (nxt, ctx, belief, prev), (tr, belief, env.task_position(nxt))

            carry = (state, ctx, jnp.zeros((model.belief_size,)), jnp.zeros((model.prev_context_size,)))
            (_, ctx, _, _), out = jax.lax.scan(step, carry, (jnp.arange(H), jax.random.split(k_steps, H)))
            return ctx, out

        ctx, (trs, belief, position) = jax.lax.scan(
            episode, model.online_init(params), (jnp.arange(E), jax.random.split(key, E)))
        mu, var = model.online_posterior(params, ctx)
        flat = lambda x: x.reshape((E * H,) + x.shape[2:])  # noqa: E731
        return ExploreLane(transitions=jax.tree.map(flat, trs), belief=flat(belief), position=position,
                           episode_return=jnp.sum(trs.reward, axis=-1), post_mu=mu, post_var=var)

    return lane


def exploit_lane_fn(cfg, env, model, nets):
    """lane(params, task, key, mu [L], var [L], deterministic) -> ExploitLane, for one unbatched task."""
    H = env.episode_length

    def lane(params, task, key, mu, var, deterministic):
        k_reset, k_z, k_steps = jax.random.split(key, 3)
        state = env.reset(k_reset, task)

        def step(carry, xs):
            state, pc, prev = carry
            t, ks = xs
            k_a, k_z = jax.random.split(ks)
            action = act(nets, params["policy"], k_a, state.obs, model.pi_latent(pc), deterministic)
            nxt = env.step(state, action, task)
            tr = _transition(model, state, action, nxt, prev, t)
            pc = model.pi_push(params, k_z, pc, state.obs, action, nxt.reward, nxt.obs)
            prev = model.prev_context(state.obs, action, nxt.reward, nxt.obs)
            return (nxt, pc, prev), (tr, env.task_position(nxt))

        carry = (state, model.pi_start(params, k_z, mu, var), jnp.zeros((model.prev_context_size,)))
        (last, _, _), (trs, position) = jax.lax.scan(step, carry, (jnp.arange(H), jax.random.split(k_steps, H)))
        # the lane never ends early (the env cannot terminate): its last step is the episode's end
        return ExploitLane(transitions=trs, position=position, episode_return=jnp.sum(trs.reward),
                           success=last.info["success"] if env.has_success else None)

    return lane
