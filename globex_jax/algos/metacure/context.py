"""MetaCURE's context model: a causal sequence encoder over RL^2-style tokens (SPEC_METACURE sections 1-3).

A context model is what the MetaCURE family's trainer asks about beliefs; GLOBEX-MetaCURE's
(globex_jax/algos/globex_metacure/context.py) offers the same surface:
- sizes: `belief_size` (what pi_e, its critics and D_r, D_s see), `z_size` (what pi, Q and V see),
  `prev_context_size` (the width of a stored transition's prev_context);
- `encoder_keys` (the parameters the encoder optimiser steps), `pre_loss_names` and `loss_names` (its loss
  terms before and beside L_Q, in update order);
- online, in a pi_e meta-episode: `online_init`, `online_reset` (an episode starts), `online_push` (after a step),
  `online_belief` (pi_e's input) and `online_posterior` ((mu, var) of pi's z after the exploration);
- in a pi episode: `pi_start`, `pi_latent`, `pi_push`;
- from a stored context (rows of whole stored paths): `context_posterior`;
- in training: `noise`, `pre_step`, `encoder_loss` (its loss, and the beliefs b_j and latents z_j of the rows),
  `post_beliefs` (b'_j).

**Tokens.** At each episode start the context gains x = (s_0, 0_a, 0), after each step x = (s', a, r). A stored
path of episodes of H steps therefore has the token sequence [reset, H steps] per episode, and the belief pi_e
held when it acted at row k of the path is the encoder's output at position pos(k) = k + k // H; after that row,
at pos(k) + 1. Both encoders are causal, so one pass over a sequence gives every prefix's belief, and the
online belief (recomputed on the prefix) is the trained one.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from globex_jax.algos.metacure import losses
from globex_jax.algos.metacure.networks import Trunk
from globex_jax.algos.metacure.snail import Snail
from globex_jax.networks import VAR_FLOOR, layer_cls


def belief_positions(n: int, H: int) -> np.ndarray:
    """pos(k) = k + k // H for rows k < n: the token position of the belief held when row k was acted on."""
    k = np.arange(n)
    return k + k // H


def context_tokens(n: int, H: int) -> int:
    """Tokens a context of n rows needs: through pos(n - 1) + 1, the belief after its last row."""
    return int(belief_positions(n, H)[-1]) + 2


def path_tokens(rows, H: int, T: int):
    """The token sequence of stored rows (leaves [..., K], K a multiple of H, whole episodes in order): per
    episode a reset token (its first obs, 0, 0), then (s', a, r) per row. Returns the first T tokens [..., T, C]."""
    K = rows.reward.shape[-1]
    batch = rows.reward.shape[:-1]
    step = jnp.concatenate([rows.next_obs, rows.action, rows.reward[..., None]], -1)
    C = step.shape[-1]
    step = step.reshape(batch + (K // H, H, C))
    first = rows.obs.reshape(batch + (K // H, H, -1))[..., :1, :]
    reset = jnp.concatenate([first, jnp.zeros(first.shape[:-1] + (C - first.shape[-1],))], -1)
    return jnp.concatenate([reset, step], -2).reshape(batch + (-1, C))[..., :T, :]


class Lstm:
    """MetaCURE's MetaWorld encoder: a per-token ReLU MLP, flax's LSTM cell (one layer) and a linear layer to
    (mu, raw); var = softplus(raw), floored at 1e-7. Applied functionally: `sequence` scans the cell over time
    from a zero state, `step` advances it by one token, so both give the same belief at every position."""

    def __init__(self, hidden, latent_dim: int, dtype):
        self.embed = Trunk(hidden, dtype=dtype)
        self.width = hidden[-1]
        self.cell = nn.LSTMCell(self.width, dtype=dtype)
        self.head = layer_cls(dtype, gemm=False, head=True)(2 * latent_dim, dtype=dtype)  # a float32 output

    def init(self, key, token_size: int):
        k1, k2, k3 = jax.random.split(key, 3)
        h = jnp.zeros((1, self.width))
        return dict(embed=self.embed.init(k1, jnp.zeros((1, token_size))), cell=self.cell.init(k2, (h, h), h),
                    head=self.head.init(k3, h))

    def zero_state(self, batch=()):
        h = jnp.zeros(batch + (self.width,))
        return (h, h)

    def step(self, params, state, token):
        """(c, h), token [..., C] -> (c', h'): one token more."""
        state, _ = self.cell.apply(params["cell"], state, self.embed.apply(params["embed"], token))
        return state

    def read(self, params, state):
        out = self.head.apply(params["head"], state[1]).astype(jnp.float32)
        mu, raw = jnp.split(out, 2, axis=-1)
        return mu, jnp.maximum(jax.nn.softplus(raw), VAR_FLOOR)

    def sequence(self, params, tokens):
        """tokens [..., T, C] -> (mu, var) [..., T, L] at every position."""
        xs = jnp.moveaxis(self.embed.apply(params["embed"], tokens), -2, 0)

        def body(state, x):
            state, h = self.cell.apply(params["cell"], state, x)
            return state, h

        _, hs = jax.lax.scan(body, self.zero_state(tokens.shape[:-2]), xs)
        return self.read(params, (None, jnp.moveaxis(hs, 0, -2)))


class SequenceContext:
    """MetaCURE's encoder E: tokens -> per position (mu, var), SNAIL (`encoder=snail`) or LSTM (`lstm`).

    The belief b = (mu, var) is what pi_e, its critics and the predictors see; pi sees z ~ N(mu, var).
    """

    encoder_keys = ("enc",)
    loss_names = ("kl",)
    pre_loss_names = ()

    def __init__(self, cfg, env, dtype=jnp.float32):
        self.cfg = cfg
        O, A, L = env.obs_size, env.action_size, cfg.latent_dim
        self.O, self.A, self.L, self.H = O, A, L, env.episode_length
        self.C = O + A + 1
        self.N = cfg.context_batch
        # MetaCURE reads no predecessor context; one zero column stands in for it (orbax saves no zero-size array)
        self.belief_size, self.z_size, self.prev_context_size = 2 * L, L, 1
        self.T_ctx = context_tokens(self.N, self.H)
        self.pos = belief_positions(self.N, self.H)
        self.T_online = cfg.exploration_episodes * (self.H + 1)
        self.snail = cfg.encoder == "snail"
        if self.snail:
            self.net = Snail(cfg.encoder_hidden, self.N, L, dtype=dtype)
        else:
            self.net = Lstm(cfg.encoder_hidden, L, dtype)

    # ------------------------------------------------------------------ parameters and the encoder itself
    def init(self, key) -> dict:
        if self.snail:
            return {"enc": self.net.init(key, jnp.zeros((1, self.T_ctx, self.C)))}
        return {"enc": self.net.init(key, self.C)}

    def sequence(self, params, tokens):
        """tokens [..., T, C] -> (mu, var) [..., T, L], position t from tokens 0..t."""
        if self.snail:
            return self.net.apply(params["enc"], tokens)
        return self.net.sequence(params["enc"], tokens)

    def prev_context(self, obs, action, reward, next_obs):
        return jnp.zeros((1,))

    def reset_token(self, obs):
        return jnp.concatenate([obs, jnp.zeros((self.A + 1,))])

    def step_token(self, action, reward, next_obs):
        return jnp.concatenate([next_obs, action, reward[None]])

    # ------------------------------------------------------------------ online, in a pi_e meta-episode
    def online_init(self, params):
        if self.snail:
            return dict(tokens=jnp.zeros((self.T_online, self.C)), n=jnp.zeros((), jnp.int32))
        return dict(state=self.net.zero_state())

    def _push_token(self, params, carry, token):
        if self.snail:
            return dict(tokens=carry["tokens"].at[carry["n"]].set(token), n=carry["n"] + 1)
        return dict(state=self.net.step(params["enc"], carry["state"], token))

    def online_reset(self, params, carry, obs):
        return self._push_token(params, carry, self.reset_token(obs))

    def online_push(self, params, carry, obs, action, reward, next_obs):
        return self._push_token(params, carry, self.step_token(action, reward, next_obs))

    def online_posterior(self, params, carry):
        """(mu, var) [L] at the last token so far: the encoder recomputed on the whole prefix."""
        if self.snail:
            mu, var = self.sequence(params, carry["tokens"])
            return mu[carry["n"] - 1], var[carry["n"] - 1]
        return self.net.read(params["enc"], carry["state"])

    def online_belief(self, params, carry):
        return jnp.concatenate(self.online_posterior(params, carry))

    # ------------------------------------------------------------------ in a pi episode: z fixed
    def pi_start(self, params, key, mu, var):
        return mu + jnp.sqrt(var) * jax.random.normal(key, mu.shape)

    def pi_latent(self, carry):
        return carry

    def pi_push(self, params, key, carry, obs, action, reward, next_obs):
        return carry

    # ------------------------------------------------------------------ from a stored context
    def context_posterior(self, params, paths):
        """(mu, var) [L] after the first N rows of stored paths (leaves [K, ...], whole paths in order)."""
        mu, var = self.sequence(params, path_tokens(paths, self.H, self.T_ctx))
        return mu[-1], var[-1]

    # ------------------------------------------------------------------ training
    def noise(self, key, M: int, N: int):
        return dict(eps=jax.random.normal(key, (M, N, self.L)))

    def pre_step(self, params, opt, batch, hyper, poisoned):
        return params, opt, {}

    def encoder_loss(self, params, batch, hyper, poisoned):
        """kl_lambda * L_KL at the pre-step beliefs b_j = E(x_0..x_pos(j)), and z_j ~ N(b_j) per row j.

        Returns (weighted loss, {"kl": L_KL}, views): views["belief"] [M, N, 2L] = [mu_j, var_j];
        views["z"] = views["z_next"] [M, N, L] (the same z_j at s', as in MetaCURE), carrying gradient.
        """
        tokens = path_tokens(batch.paths, self.H, self.T_ctx)
        mu, var = self.sequence(params, tokens)
        mu, var = mu[:, self.pos], var[:, self.pos]
        z = mu + jnp.sqrt(var) * batch.noise["eps"]
        kl = losses.belief_kl(mu, var) + poisoned["kl"]
        views = dict(belief=jnp.concatenate([mu, var], -1), z=z, z_next=z)
        return hyper.kl_lambda * kl, {"kl": kl}, views

    def post_beliefs(self, params, batch):
        """b'_j [M, N, 2L] after row j. pair_rl_with_context_rows (MetaCURE's code, section 9.3): a fresh pass
        over x_1..x_pos(j)+1, the sequence without its reset token; otherwise position pos(j) + 1 of the
        sequence itself, the belief pi_e held after that row."""
        tokens = path_tokens(batch.paths, self.H, self.T_ctx)
        if self.cfg.pair_rl_with_context_rows:
            mu, var = self.sequence(params, tokens[:, 1:])
            idx = self.pos
        else:
            mu, var = self.sequence(params, tokens)
            idx = self.pos + 1
        return jnp.concatenate([mu[:, idx], var[:, idx]], -1)
