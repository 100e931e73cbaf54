import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from globex_jax import losses
from globex_jax.distributions import kl_normal
from globex_jax.networks import ClubNet


def _explicit_mi(mu, logvar, z_g, same_task_negatives):
    """The vCLUB bound with its negative term written as an explicit mean over row pairs."""
    M, N, L = mu.shape
    mu, logvar = np.asarray(mu, np.float64).reshape(M * N, L), np.asarray(logvar, np.float64).reshape(M * N, L)
    y = np.repeat(np.asarray(z_g, np.float64), N, axis=0)
    task = np.repeat(np.arange(M), N)
    inv = 1.0 / (2.0 * np.exp(logvar))
    total = 0.0
    for i in range(M * N):
        pos = -((y[i] - mu[i]) ** 2)
        js = np.arange(M * N) if same_task_negatives else np.flatnonzero(task != task[i])
        neg = np.mean((y[js] - mu[i]) ** 2, axis=0)
        total += np.sum((pos + neg) * inv[i])
    return total / (M * N)


@pytest.mark.parametrize("negatives", ["all_pairs", "other_tasks"])
def test_mi_linear_form_equals_explicit_all_pairs(negatives):
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    M, N, L = 4, 6, 5
    mu = jax.random.normal(k[0], (M, N, L))
    logvar = jnp.tanh(jax.random.normal(k[1], (M, N, L)))
    z_g = jax.random.normal(k[2], (M, L)) * 2.0
    fast = losses.mi_upper_bound(mu, logvar, z_g, negatives)
    np.testing.assert_allclose(fast, _explicit_mi(mu, logvar, z_g, negatives == "all_pairs"), rtol=1e-4, atol=1e-5)


def _fit_club_estimate(rho, L=5, n=512, steps=1500, seed=0):
    """Fit g(y|x) on correlated Gaussians by Eq. 4, then evaluate the Eq. 3 bound on fresh samples."""
    net = ClubNet(32, L)
    kx, ke, kp, kx2, ke2 = jax.random.split(jax.random.PRNGKey(seed), 5)

    def draw(kx, ke):
        x = jax.random.normal(kx, (n, L))
        return x, rho * x + np.sqrt(1.0 - rho**2) * jax.random.normal(ke, (n, L))

    x, y = draw(kx, ke)
    params = net.init(kp, x)
    opt = optax.adam(3e-3)
    st = opt.init(params)

    @jax.jit
    def step(carry, _):
        params, st = carry
        g = jax.grad(lambda p: losses.club_nll(*net.apply(p, x), y))(params)
        upd, st = opt.update(g, st)
        return (optax.apply_updates(params, upd), st), None

    (params, _), _ = jax.lax.scan(step, (params, st), None, length=steps)
    x2, y2 = draw(kx2, ke2)
    mu, logvar = net.apply(params, x2)
    # Rows as "tasks" of one row each: the bound over all pairs of (x_i, y_j).
    return float(losses.mi_upper_bound(mu[:, None], logvar[:, None], y2))


def test_club_estimate_bounds_known_mi_and_grows_with_rho():
    L = 5
    estimates = []
    for rho in (0.0, 0.5, 0.9):
        true_mi = -L / 2 * np.log(1 - rho**2)
        est = _fit_club_estimate(rho, L)
        assert est >= true_mi - 0.25, (rho, est, true_mi)
        estimates.append(est)
    assert estimates[0] < estimates[1] < estimates[2], estimates


def test_kl_local_sums_rows_tasks_and_dims():
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    shape = (2, 3, 5)
    mu_q, mu_p = jax.random.normal(k[0], shape), jax.random.normal(k[1], shape)
    var_q, var_p = jnp.exp(jax.random.normal(k[2], shape)), jnp.exp(jax.random.normal(k[3], shape))
    np.testing.assert_allclose(losses.kl_local(mu_q, var_q, mu_p, var_p), np.sum(kl_normal(mu_q, var_q, mu_p, var_p)),
                               rtol=1e-5)


def test_transition_loss_is_a_sum_of_component_means():
    recon = jnp.arange(2 * 3 * 6, dtype=jnp.float32).reshape(2, 3, 6) / 10
    target = jnp.zeros_like(recon)
    sizes = (2, 3, 1)
    want = sum(np.mean(np.asarray(recon)[..., a:b] ** 2) for a, b in ((0, 2), (2, 5), (5, 6)))
    np.testing.assert_allclose(losses.transition_loss(recon, target, sizes), want, rtol=1e-6)
