"""Gaussian factors, their product, KL terms and the tanh-Gaussian policy (SPEC section 1)."""

from __future__ import annotations

import distrax
import jax
import jax.numpy as jnp


def product_of_gaussians(mu, var, mask=None):
    """Posterior of N Gaussian factors over the context axis -2.

    mu, var: [..., N, L]; mask: [..., N] (1 = use the factor) or None.
    Returns (mu, var) [..., L] with var = 1 / sum(1 / var_n), mu = var * sum(mu_n / var_n).
    A fully masked context gives the N(0, I) prior.
    """
    prec = 1.0 / var
    if mask is not None:
        m = mask[..., None].astype(var.dtype)
        prec = jnp.where(m > 0, prec, 0.0)
        mu = jnp.where(m > 0, mu, 0.0)
        empty = jnp.sum(m, axis=-2) == 0
        total = jnp.where(empty, 1.0, jnp.sum(prec, axis=-2))
        var_out = 1.0 / total
        return jnp.where(empty, 0.0, var_out * jnp.sum(mu * prec, axis=-2)), var_out
    var_out = 1.0 / jnp.sum(prec, axis=-2)
    return var_out * jnp.sum(mu * prec, axis=-2), var_out


def normal(mu, var):
    return distrax.Normal(mu, jnp.sqrt(var))


def kl_normal(mu_q, var_q, mu_p, var_p):
    """KL(N(mu_q, var_q) || N(mu_p, var_p)), summed over the last (latent) axis."""
    return jnp.sum(normal(mu_q, var_q).kl_divergence(normal(mu_p, var_p)), axis=-1)


def kl_standard(mu, var):
    """KL(N(mu, var) || N(0, I)), summed over the last axis."""
    return kl_normal(mu, var, jnp.zeros_like(mu), jnp.ones_like(var))


def sample_gaussian(key, mu, var):
    return mu + jnp.sqrt(var) * jax.random.normal(key, mu.shape, mu.dtype)


def embedding_input(key, mu, var, sample: bool):
    """What pi, Q and V see of an embedding: a sample, or [mu, var] for the Fig. 10 ablation."""
    if sample:
        return sample_gaussian(key, mu, var)
    return jnp.concatenate([mu, var], axis=-1)


def log1m_tanh_sq(u):
    """log(1 - tanh(u)^2) in the stable form 2 * (log 2 - u - softplus(-2u))."""
    return 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def tanh_gaussian_sample(key, mean, log_std):
    """Reparameterised a = tanh(u), u ~ N(mean, std). Returns (a, log pi(a)) with log pi summed over dims."""
    std = jnp.exp(log_std)
    u = mean + std * jax.random.normal(key, mean.shape, mean.dtype)
    logp = jnp.sum(distrax.Normal(mean, std).log_prob(u) - log1m_tanh_sq(u), axis=-1)
    return jnp.tanh(u), logp
