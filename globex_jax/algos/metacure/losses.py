"""The MetaCURE family's loss terms beyond the project's SAC losses (globex_jax/losses.py), one function each.

Shapes: M = meta_batch tasks, N = rows per task (context positions = RL rows), L = latent size, O = obs size.
SPEC_METACURE section 3 gives the update they belong to.
"""

from __future__ import annotations

import jax.numpy as jnp

# MetaCURE's policy regularisers (SPEC_METACURE section 7): the pre-tanh term has weight 0.
POLICY_MEAN_REG = 1e-3
POLICY_STD_REG = 1e-3


def belief_kl(mu, var):
    """MetaCURE's KL term, as its code computes it (SPEC_METACURE section 9.4, reproduced): the mean over rows of
    0.5 * sum_d (v_d^2 - 2 ln v_d + mu_d^2 - 1) with v the variance, i.e. KL(N(mu, v^2) || N(0, I)), the
    variance read as a standard deviation. Its minimum is still v = 1. mu, var: [..., L] -> []."""
    return jnp.mean(0.5 * jnp.sum(var**2 - 2.0 * jnp.log(var) + mu**2 - 1.0, axis=-1))


def policy_regularizer(mean, log_std):
    """1e-3 mean(mean^2) + 1e-3 mean(log_std^2) of the pre-tanh Gaussian's outputs, added to L_pi and L_pi_e."""
    return POLICY_MEAN_REG * jnp.mean(mean**2) + POLICY_STD_REG * jnp.mean(log_std**2)


def mse(pred, target):
    """The predictors' loss (D_r, D_s, B_r, B_s): the mean squared error over rows and dimensions."""
    return jnp.mean((pred - target) ** 2)


def intrinsic_reward(dec_r, oracle_r, reward, dec_s=None, oracle_s=None, next_obs=None):
    """MetaCURE's empowerment (information-gain) reward of each row (SPEC_METACURE section 3):

        r_int = (D_r(b, s, a) - r)^2 - (B_r(s, a) - r)^2
                [+ mean_d (D_s(b, s, a) - s')^2 - mean_d (B_s(s, a) - s')^2 with consider_dynamics],

    the belief-conditioned predictor's error, at the belief b held before the transition, minus the task
    oracle's: large where the belief does not yet explain the transition, about 0 where it does.
    dec_r, oracle_r, reward: [...]; dec_s, oracle_s, next_obs: [..., O] or None.
    """
    out = (dec_r - reward) ** 2 - (oracle_r - reward) ** 2
    if dec_s is not None:
        out = out + jnp.mean((dec_s - next_obs) ** 2, axis=-1) - jnp.mean((oracle_s - next_obs) ** 2, axis=-1)
    return out
