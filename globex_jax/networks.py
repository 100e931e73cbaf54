"""Flax modules: encoders, decoder, vCLUB net, actor and critics (SPEC section 1).

Every module works on any leading batch shape: inputs are [..., features].

`dtype` is the compute dtype (config field `compute_dtype`): the dtype of the activations and of the matmul
inputs. Parameters are float32 whatever it is (flax's `param_dtype`), so the optimiser's states and updates stay
float32, and every module returns float32, so the losses are computed in float32.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

xavier_normal = nn.initializers.xavier_normal()
xavier_uniform = nn.initializers.xavier_uniform()
zeros = nn.initializers.zeros

VAR_FLOOR = 1e-7
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    kernel_init: nn.initializers.Initializer = xavier_normal
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dense = lambda w: nn.Dense(w, kernel_init=self.kernel_init, bias_init=zeros, dtype=self.dtype)  # noqa: E731
        for width in self.hidden:
            x = nn.relu(dense(width)(x))
        return dense(self.out)(x).astype(jnp.float32)


class GaussianEncoder(nn.Module):
    """One transition c [..., C] -> (mu, var) [..., L]; var = softplus(raw) floored at 1e-7."""

    hidden: Sequence[int]
    latent_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, c):
        h = MLP(self.hidden, 2 * self.latent_dim, dtype=self.dtype)(c)
        mu, raw = jnp.split(h, 2, axis=-1)
        return mu, jnp.maximum(jax.nn.softplus(raw), VAR_FLOOR)


class ClubNet(nn.Module):
    """vCLUB's Gaussian g(y | x): x [..., L] -> (mu, logvar) [..., L]; logvar is tanh-bounded."""

    hidden: int
    latent_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dense = lambda w: nn.Dense(w, dtype=self.dtype)  # noqa: E731
        mu = dense(self.latent_dim)(nn.relu(dense(self.hidden)(x))).astype(jnp.float32)
        logvar = jnp.tanh(dense(self.latent_dim)(nn.relu(dense(self.hidden)(x))).astype(jnp.float32))
        return mu, logvar


class Policy(nn.Module):
    """[s, z] -> (mean, log_std) of the pre-tanh Gaussian; log_std clipped to [-20, 2]."""

    hidden: Sequence[int]
    action_size: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dense = lambda w: nn.Dense(w, kernel_init=xavier_uniform, bias_init=zeros, dtype=self.dtype)  # noqa: E731
        for width in self.hidden:
            x = nn.relu(dense(width)(x))
        mean = dense(self.action_size)(x).astype(jnp.float32)
        log_std = dense(self.action_size)(x).astype(jnp.float32)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Scalar(nn.Module):
    """Q(s, a, z) or V(s, z): inputs concatenated upstream, [..., D] -> [...]."""

    hidden: Sequence[int]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        return MLP(self.hidden, 1, dtype=self.dtype)(x)[..., 0]


class Networks:
    """The modules of one run, built from static sizes."""

    def __init__(self, cfg, obs_size: int, action_size: int, context_size: int):
        L = cfg.latent_dim
        dt = jnp.dtype(cfg.compute_dtype)
        self.globex = cfg.algo == "globex"
        self.enc_g = GaussianEncoder(cfg.encoder_hidden, L, dtype=dt)
        self.enc_l = GaussianEncoder(cfg.encoder_hidden, L, dtype=dt)
        self.dec = MLP(cfg.decoder_hidden, context_size, dtype=dt)
        self.club = ClubNet(cfg.club_hidden, L, dtype=dt)
        self.policy = Policy(cfg.rl_hidden, action_size, dtype=dt)
        self.q = Scalar(cfg.rl_hidden, dtype=dt)
        self.v = Scalar(cfg.rl_hidden, dtype=dt)
        self.obs_size, self.action_size, self.context_size = obs_size, action_size, context_size
        zg = L if cfg.sample_global_embedding else 2 * L
        zl = (L if cfg.sample_local_embedding else 2 * L) if self.globex else 0
        self.z_size = zg + zl

    def init(self, key):
        """All parameters. Q1 and Q2 get independent initialisations [dev]."""
        ks = jax.random.split(key, 8)
        c = jnp.zeros((1, self.context_size))
        L = self.enc_g.latent_dim
        s = jnp.zeros((1, self.obs_size))
        a = jnp.zeros((1, self.action_size))
        z = jnp.zeros((1, self.z_size))
        params = {
            "enc_g": self.enc_g.init(ks[0], c),
            "policy": self.policy.init(ks[4], jnp.concatenate([s, z], -1)),
            "q1": self.q.init(ks[5], jnp.concatenate([s, a, z], -1)),
            "q2": self.q.init(ks[6], jnp.concatenate([s, a, z], -1)),
            "v": self.v.init(ks[7], jnp.concatenate([s, z], -1)),
        }
        if self.globex:
            params["enc_l"] = self.enc_l.init(ks[1], c)
            params["dec"] = self.dec.init(ks[2], jnp.zeros((1, 2 * L)))
            params["club"] = self.club.init(ks[3], jnp.zeros((1, L)))
        return params
