"""One episode slot of one task, written once and vmapped everywhere (SPEC section 3).

Within an episode z_g stays fixed and z_l is resampled from q_l(. | c_t) after
every step; with the GRU local encoder (`local_encoder=gru`) from q_l(. | c_{0:t}),
the head of the GRU state updated with c_t, and that state rides in the scan's
carry (None, no leaf, with the MLP encoder). A training slot runs exactly H steps
and auto-resets inside the slot after a termination (fresh env state, fresh z_g
from the same distribution, z_l and the GRU state reset). An evaluation episode
does not reset: steps after termination are masked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from globex_jax.distributions import embedding_input, tanh_gaussian_sample
from globex_jax.networks import gru_head, gru_initial, gru_step
from globex_jax.replay import Transition, context_vector


@struct.dataclass
class Episode:
    transitions: Transition  # leaves [H, ...]
    valid: jax.Array  # [H] 1.0 while the episode runs, 0.0 after a termination (evaluation only)
    position: jax.Array  # [H, 2] for trajectory plots
    episode_return: jax.Array  # [] undiscounted, over valid steps
    # [] bool: the env's success flag at the episode's last valid step; None for envs without one
    success: jax.Array | None = None


class Agent:
    """The acting side of the networks: how pi and the encoders are queried during a rollout."""

    def __init__(self, cfg, nets, env, use_next_obs: bool):
        self.cfg, self.nets, self.env, self.use_next_obs = cfg, nets, env, use_next_obs
        self.globex = cfg.algo == "globex"
        self.gru = nets.gru
        self.L = cfg.latent_dim

    def global_input(self, key, mu, var):
        return embedding_input(key, mu, var, self.cfg.sample_global_embedding)

    def local_from_context(self, params, key, ctx):
        """z_l input after a transition with context ctx [..., C] (empty for PEARL).

        MLP encoder only: the GRU's z_l depends on the episode so far (`local_after`)."""
        if not self.globex:
            return jnp.zeros(ctx.shape[:-1] + (0,))
        if self.gru:
            raise ValueError("local_from_context: the gru local encoder needs its state; use local_after")
        mu, var = self.nets.enc_l.apply(params["enc_l"], ctx)
        return embedding_input(key, mu, var, self.cfg.sample_local_embedding)

    def local_initial(self, params, key, batch_shape=()):
        """z_l at an episode start: from q_l(. | 0) (`encoder_zero`) or N(0, I) (`normal`)."""
        if not self.globex:
            return jnp.zeros(batch_shape + (0,))
        if self.gru:
            return self.local_start(params, key, batch_shape)[1]
        if self.cfg.local_init == "encoder_zero":
            return self.local_from_context(params, key, jnp.zeros(batch_shape + (self.nets.context_size,)))
        mu, var = jnp.zeros(batch_shape + (self.L,)), jnp.ones(batch_shape + (self.L,))
        return embedding_input(key, mu, var, self.cfg.sample_local_embedding)

    def gru_initial(self, params, batch_shape=()):
        """The GRU state h_{-1} at an episode start [*batch_shape, W]; None without a GRU."""
        if not self.gru:
            return None
        h = gru_initial(self.nets.enc_l, params["enc_l"], self.nets.context_size)
        return jnp.broadcast_to(h, batch_shape + h.shape)

    def local_start(self, params, key, batch_shape=()):
        """(GRU state, z_l input) at an episode start; the state is None without a GRU.

        With the GRU: h_{-1}, and z_l from its head q_l(. | 0) (`encoder_zero`) or from N(0, I) (`normal`).
        """
        if not self.gru:
            return None, self.local_initial(params, key, batch_shape)
        h = self.gru_initial(params, batch_shape)
        if self.cfg.local_init == "encoder_zero":
            mu, var = gru_head(self.nets.enc_l, params["enc_l"], h)
        else:
            mu, var = jnp.zeros(batch_shape + (self.L,)), jnp.ones(batch_shape + (self.L,))
        return h, embedding_input(key, mu, var, self.cfg.sample_local_embedding)

    def local_after(self, params, key, h, ctx):
        """(GRU state, z_l input) after a transition with context ctx [..., C] from the state h (None without
        a GRU): the MLP's q_l(. | c_t), or the head of h_t = GRU(h, c_t)."""
        if not self.gru:
            return None, self.local_from_context(params, key, ctx)
        h = gru_step(self.nets.enc_l, params["enc_l"], h, ctx)
        mu, var = gru_head(self.nets.enc_l, params["enc_l"], h)
        return h, embedding_input(key, mu, var, self.cfg.sample_local_embedding)

    def act(self, params, key, obs, zg, zl, deterministic):
        """deterministic: a Python bool, or a traced bool [] (both actions are then computed, one kept)."""
        mean, log_std = self.nets.policy.apply(params["policy"], jnp.concatenate([obs, zg, zl], axis=-1))
        if deterministic is True:
            return jnp.tanh(mean)
        sampled = tanh_gaussian_sample(key, mean, log_std)[0]
        if deterministic is False:
            return sampled
        return jnp.where(deterministic, jnp.tanh(mean), sampled)


def final_flag(flags: jax.Array, valid: jax.Array) -> jax.Array:
    """flags [H] (bool) at the last step where valid [H] (1.0 then 0.0) is set: the episode's end."""
    last = jnp.maximum(jnp.sum(valid > 0) - 1, 0)
    return flags[last]


def make_episode_fn(agent: Agent, deterministic: bool, auto_reset: bool):
    """episode(params, task, key, zg_mu [L], zg_var [L]) -> Episode, for one unbatched task."""
    episode = episode_fn(agent)
    return lambda params, task, key, zg_mu, zg_var: episode(params, task, key, zg_mu, zg_var, deterministic,
                                                            auto_reset)


def batched_as(tree, key):
    """`tree`, value for value, made to depend on `key` at trace time. Under vmap a leaf that is the same for every
    batch member (a constant, or a field of the reset state that no key or task reaches) is then batched from the
    start. `lax.scan`'s batching rule batches its body once more whenever a carry that starts unbatched comes out
    batched, and the episode body holds the whole physics step, so a carry batched from the start halves that
    part of tracing under each vmap (the episodes', the runs'). A select with a predicate that is always false
    changes no bit (XLA folds it)."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    never = (data.reshape(-1)[0] & 0) != 0
    return jax.tree.map(lambda x: jnp.where(never, x, x), tree)


def episode_fn(agent: Agent):
    """episode(params, task, key, zg_mu [L], zg_var [L], deterministic, auto_reset) -> Episode, one unbatched task.

    The two flags are Python bools (the program is specialised to them) or traced bools [], so that one
    compiled episode body can run training and evaluation episodes side by side in one vmap.
    """
    env = agent.env
    H = env.episode_length

    def episode(params, task, key, zg_mu, zg_var, deterministic, auto_reset):
        if not env.can_terminate:
            auto_reset = False
        k_reset, k_zg, k_zl, key = jax.random.split(key, 4)
        state0 = env.reset(k_reset, task)
        zg0 = agent.global_input(k_zg, zg_mu, zg_var)
        h0, zl0 = agent.local_start(params, k_zl)
        carry0 = batched_as((
            state0,
            zg0,
            zl0,
            h0,
            jnp.zeros((agent.nets.context_size,)),
            jnp.ones(()),
            jnp.zeros((), bool),
            key,
        ), key)

        def step(carry, _):
            state, zg, zl, h, prev_ctx, is_first, done, key = carry
            key, k_a, k_zl, k_reset, k_zg, k_zl0 = jax.random.split(key, 6)
            action = agent.act(params, k_a, state.obs, zg, zl, deterministic)
            nxt = env.step(state, action, task)
            ctx = context_vector(state.obs, action, nxt.reward, nxt.obs, agent.use_next_obs)
            tr = Transition(
                obs=state.obs, action=action, reward=nxt.reward, next_obs=nxt.obs,
                terminal=nxt.terminated.astype(jnp.float32), prev_context=prev_ctx, is_first=is_first,
                prev_hidden=h,
            )
            valid = 1.0 - done.astype(jnp.float32)
            position = env.task_position(nxt)
            success = nxt.info["success"] if env.has_success else None
            h_next, zl_next = agent.local_after(params, k_zl, h, ctx)
            if auto_reset is False:
                new_state, new_zg, new_zl, new_h, new_prev = nxt, zg, zl_next, h_next, ctx
                new_first = jnp.zeros(())
                new_done = done | nxt.terminated
            else:
                term = nxt.terminated
                reset = term & auto_reset
                fresh = env.reset(k_reset, task)
                pick = lambda a, b: jnp.where(reset, a, b)  # noqa: E731
                new_state = jax.tree.map(pick, fresh, nxt)
                new_zg = pick(agent.global_input(k_zg, zg_mu, zg_var), zg)
                h_fresh, zl_fresh = agent.local_start(params, k_zl0)
                new_zl = pick(zl_fresh, zl_next)
                new_h = jax.tree.map(pick, h_fresh, h_next)
                new_prev = pick(jnp.zeros_like(ctx), ctx)
                new_first = reset.astype(jnp.float32)
                new_done = done | (term & jnp.logical_not(auto_reset))
            out = (tr, valid, position, success)
            return (new_state, new_zg, new_zl, new_h, new_prev, new_first, new_done, key), out

        _, (trs, valid, position, success) = jax.lax.scan(step, carry0, None, length=H)
        ret = jnp.sum(jnp.where(valid > 0, trs.reward, 0.0))
        return Episode(transitions=trs, valid=valid, position=position, episode_return=ret,
                       success=None if success is None else final_flag(success, valid))

    return episode
