import distrax
import jax
import jax.numpy as jnp
import numpy as np

from globex_jax.distributions import (
    kl_normal,
    kl_standard,
    log1m_tanh_sq,
    product_of_gaussians,
    tanh_gaussian_sample,
)


def _factors(key, n=7, L=5):
    k1, k2 = jax.random.split(key)
    return jax.random.normal(k1, (n, L)), jax.nn.softplus(jax.random.normal(k2, (n, L))) + 0.05


def test_product_matches_closed_form():
    mu, var = _factors(jax.random.PRNGKey(0))
    m, v = product_of_gaussians(mu, var)
    prec = (1.0 / np.asarray(var, np.float64)).sum(0)
    np.testing.assert_allclose(v, 1.0 / prec, rtol=1e-5)
    np.testing.assert_allclose(m, (np.asarray(mu) / np.asarray(var)).sum(0) / prec, rtol=1e-4, atol=1e-6)


def test_product_is_permutation_invariant():
    mu, var = _factors(jax.random.PRNGKey(1))
    perm = jax.random.permutation(jax.random.PRNGKey(2), mu.shape[0])
    a, b = product_of_gaussians(mu, var), product_of_gaussians(mu[perm], var[perm])
    np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-5)


def test_confident_factor_dominates():
    mu, var = _factors(jax.random.PRNGKey(3))
    var = var.at[4].set(1e-6)
    m, v = product_of_gaussians(mu, var)
    np.testing.assert_allclose(m, mu[4], atol=1e-4)
    assert np.all(np.asarray(v) <= 1e-6)


def test_masked_product_uses_only_valid_factors():
    mu, var = _factors(jax.random.PRNGKey(4))
    mask = jnp.array([1, 0, 1, 1, 0, 0, 1])
    m, v = product_of_gaussians(mu, var, mask)
    keep = np.asarray(mask, bool)
    m2, v2 = product_of_gaussians(mu[keep], var[keep])
    np.testing.assert_allclose(m, m2, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v, v2, rtol=1e-5)
    m0, v0 = product_of_gaussians(mu, var, jnp.zeros(7))
    np.testing.assert_array_equal(m0, 0.0)
    np.testing.assert_array_equal(v0, 1.0)


def test_kl_terms_match_distrax_and_closed_form():
    mu, var = _factors(jax.random.PRNGKey(5), n=4)
    mu_p, var_p = _factors(jax.random.PRNGKey(6), n=4)
    closed = 0.5 * np.sum(var + mu**2 - 1.0 - np.log(var), -1)
    np.testing.assert_allclose(kl_standard(mu, var), closed, rtol=1e-5)
    closed2 = 0.5 * np.sum(np.log(var_p / var) + (var + (mu - mu_p) ** 2) / var_p - 1.0, -1)
    np.testing.assert_allclose(kl_normal(mu, var, mu_p, var_p), closed2, rtol=1e-5)
    dx = distrax.MultivariateNormalDiag(mu, jnp.sqrt(var)).kl_divergence(
        distrax.MultivariateNormalDiag(mu_p, jnp.sqrt(var_p)))
    np.testing.assert_allclose(kl_normal(mu, var, mu_p, var_p), dx, rtol=1e-5)


def test_tanh_gaussian_log_prob():
    u = jnp.linspace(-4.0, 4.0, 41)
    np.testing.assert_allclose(log1m_tanh_sq(u), np.log(1.0 - np.tanh(np.asarray(u, np.float64)) ** 2), atol=1e-5)
    assert np.isfinite(np.asarray(log1m_tanh_sq(jnp.array([-50.0, 50.0])))).all()
    mean, log_std = jnp.array([0.3, -0.2]), jnp.array([-0.5, 0.1])
    a, logp = tanh_gaussian_sample(jax.random.PRNGKey(0), mean, log_std)
    ref = distrax.Transformed(distrax.MultivariateNormalDiag(mean, jnp.exp(log_std)), distrax.Block(distrax.Tanh(), 1))
    np.testing.assert_allclose(logp, ref.log_prob(a), rtol=1e-4)
