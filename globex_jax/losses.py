"""Loss functions, one per equation of the paper (SPEC section 2).

Shapes: M = meta_batch tasks, N = context rows per task, B = RL rows per task,
L = latent size, C = context width.
"""

from __future__ import annotations

import jax.numpy as jnp

from globex_jax.distributions import kl_normal, kl_standard


def transition_loss(recon, target, sizes):
    """Eq. 1, as the code computes it: the MSE of each context component, summed over components.

    recon, target: [M, N, C]; sizes: the widths of (obs, act, reward[, next_obs]) along C.
    (Eq. 1 writes a sum over rows; the code's per-component mean is what the betas were tuned with [dev].)
    """
    total, start = 0.0, 0
    for size in sizes:
        total = total + jnp.mean((recon[..., start : start + size] - target[..., start : start + size]) ** 2)
        start += size
    return total


def kl_global(mu_g, var_g):
    """KL(q_g || N(0, I)) summed over latent dimensions and tasks. mu_g, var_g: [M, L]."""
    return jnp.sum(kl_standard(mu_g, var_g))


def kl_local(mu_l, var_l, mu_prior, var_prior):
    """KL(q_l(.|c_t) || p(z_t^l)) summed over dimensions, rows and tasks. All [M, N, L]."""
    return jnp.sum(kl_normal(mu_l, var_l, mu_prior, var_prior))


def club_nll(mu, logvar, y):
    """Eq. 4: vCLUB's negative Gaussian log-likelihood of y under g(.|x), up to a constant.

    mu, logvar, y: [R, L] (rows R). Mean over rows, summed over dimensions.
    """
    return jnp.mean(jnp.sum(0.5 * ((y - mu) ** 2 / jnp.exp(logvar) + logvar), axis=-1))


def mi_upper_bound(mu, logvar, z_g, negatives: str = "all_pairs"):
    """Eq. 3: the vCLUB upper bound on I(z_g; z_l) in O(N L).

    mu, logvar: [M, N, L], g's Gaussian over z_g given each row's z_l.
    z_g: [M, L], the global sample of each row's task (y_i = z_g of row i's task).
    negatives: "all_pairs" averages the negative term over all rows, same-task ones
    included (the code's); "other_tasks" excludes the rows of the same task.
    Uses mean_j (y_j - mu_i)^2 = Var(y) + (mean(y) - mu_i)^2 (population variance).
    """
    M = z_g.shape[0]
    y = z_g[:, None, :]
    inv = 1.0 / (2.0 * jnp.exp(logvar))
    positive = -((y - mu) ** 2)
    # Every task contributes the same number of rows, so row statistics equal task statistics.
    mean_y = jnp.mean(z_g, axis=0)
    var_y = jnp.mean((z_g - mean_y) ** 2, axis=0)
    all_sq = var_y + (mean_y - mu) ** 2  # mean over all rows j of (y_j - mu_i)^2
    if negatives == "all_pairs":
        negative = all_sq
    elif negatives == "other_tasks":
        negative = (M * all_sq - (y - mu) ** 2) / (M - 1)
    else:
        raise ValueError(f"mi_negatives: unknown value {negatives!r}")
    return jnp.mean(jnp.sum((positive + negative) * inv, axis=-1))


def q_loss(q1, q2, target):
    """Eq. 5 for twin critics: MSE of Q1 and of Q2 against the (stop-gradient) target. [M, B] each."""
    return jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2)


def v_loss(v, target):
    """Eq. 7: MSE of V against sg(min Q - log pi). [M, B] each."""
    return jnp.mean((v - target) ** 2)


def policy_loss(log_pi, min_q):
    """Eq. 6 with entropy weight 1 (the reward scale plays the temperature): mean(log pi - min Q)."""
    return jnp.mean(log_pi - min_q)
