"""The MetaCURE family's losses, intrinsic reward and encoder blocks against hand computations."""

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from globex_jax.algos.globex_metacure.context import prefix_posteriors
from globex_jax.algos.metacure import losses
from globex_jax.algos.metacure.context import Lstm, belief_positions, context_tokens, path_tokens
from globex_jax.algos.metacure.snail import AttentionBlock, CausalConv, Snail, tc_depth
from globex_jax.distributions import product_of_gaussians
from globex_jax.replay import Transition


def _normal(seed, *shape):
    return np.asarray(jax.random.normal(jax.random.PRNGKey(seed), shape), np.float64)


def test_belief_kl_reads_the_variance_as_a_standard_deviation():
    mu, var = _normal(0, 3, 4, 2), np.exp(_normal(1, 3, 4, 2))
    by_hand = np.mean(0.5 * np.sum(var**2 - 2 * np.log(var) + mu**2 - 1, axis=-1))
    np.testing.assert_allclose(losses.belief_kl(jnp.asarray(mu), jnp.asarray(var)), by_hand, rtol=1e-5)
    # It is KL(N(mu, var^2) || N(0, I)), zero at the prior (MetaCURE's code, SPEC_METACURE 9.4).
    kl = distrax.Normal(mu, var).kl_divergence(distrax.Normal(0.0, 1.0)).sum(-1).mean()
    np.testing.assert_allclose(losses.belief_kl(jnp.asarray(mu), jnp.asarray(var)), kl, rtol=1e-5)
    assert float(losses.belief_kl(jnp.zeros((2, 3)), jnp.ones((2, 3)))) == 0.0


def test_policy_regularizer_and_mse_by_hand():
    mean, log_std = _normal(2, 5, 3), _normal(3, 5, 3)
    want = 1e-3 * np.mean(mean**2) + 1e-3 * np.mean(log_std**2)
    np.testing.assert_allclose(losses.policy_regularizer(jnp.asarray(mean), jnp.asarray(log_std)), want, rtol=1e-5)
    np.testing.assert_allclose(losses.mse(jnp.ones((2, 3)), jnp.zeros((2, 3))), 1.0)


def test_intrinsic_reward_known_answers():
    r = jnp.array([1.0, -2.0, 0.5])
    # A belief that predicts as well as the task oracle earns nothing; one off by 2 where the oracle is exact, 4.
    np.testing.assert_allclose(losses.intrinsic_reward(r, r, r), 0.0)
    np.testing.assert_allclose(losses.intrinsic_reward(r + 2.0, r, r), 4.0)
    # Errors: decoder 3, oracle 1 -> 9 - 1; the belief's error below the oracle's gives a negative reward.
    np.testing.assert_allclose(losses.intrinsic_reward(r + 3.0, r - 1.0, r), 8.0)
    np.testing.assert_allclose(losses.intrinsic_reward(r, r + 1.0, r), -1.0)
    # With next-state prediction: + mean_d of the decoder's squared error - mean_d of the oracle's.
    s = jnp.zeros((3, 2))
    out = losses.intrinsic_reward(r, r, r, dec_s=s + jnp.array([1.0, 3.0]), oracle_s=s + 1.0, next_obs=s)
    np.testing.assert_allclose(out, (1 + 9) / 2 - 1.0)


def test_prefix_posteriors_are_products_of_every_prefix():
    mu, var = _normal(4, 2, 5, 3), np.exp(_normal(5, 2, 5, 3))
    pre_mu, pre_var, post_mu, post_var = (np.asarray(x) for x in prefix_posteriors(jnp.asarray(mu), jnp.asarray(var)))
    np.testing.assert_array_equal(pre_mu[:, 0], 0.0)
    np.testing.assert_array_equal(pre_var[:, 0], 1.0)
    for j in range(5):
        m, v = product_of_gaussians(jnp.asarray(mu[:, : j + 1]), jnp.asarray(var[:, : j + 1]))
        np.testing.assert_allclose(post_mu[:, j], m, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(post_var[:, j], v, rtol=1e-5)
        if j:
            np.testing.assert_allclose(pre_mu[:, j], post_mu[:, j - 1])


def test_token_layout_and_belief_positions():
    """Two episodes of H = 3 rows: [reset, 3 steps] per episode; the belief for row k sits at k + k // H."""
    H, K, O, A = 3, 6, 2, 1
    obs = np.arange(K * O, dtype=np.float32).reshape(K, O)
    rows = Transition(obs=jnp.asarray(obs), action=jnp.arange(K, dtype=jnp.float32)[:, None] + 100,
                      reward=jnp.arange(K, dtype=jnp.float32) + 200, next_obs=jnp.asarray(obs) + 0.5,
                      terminal=jnp.zeros(K), prev_context=jnp.zeros((K, 1)), is_first=jnp.zeros(K))
    tok = np.asarray(path_tokens(rows, H, 8))
    assert tok.shape == (8, O + A + 1)
    np.testing.assert_array_equal(tok[0], [*obs[0], 0, 0])
    np.testing.assert_array_equal(tok[1], [*(obs[0] + 0.5), 100, 200])
    np.testing.assert_array_equal(tok[3], [*(obs[2] + 0.5), 102, 202])  # the first episode's last step
    np.testing.assert_array_equal(tok[4], [*obs[3], 0, 0])  # the second episode's reset token
    np.testing.assert_array_equal(tok[5], [*(obs[3] + 0.5), 103, 203])
    np.testing.assert_array_equal(belief_positions(6, H), [0, 1, 2, 4, 5, 6])
    assert context_tokens(6, H) == 8 and context_tokens(64, 64) == 65


def test_causal_conv_by_hand():
    conv = CausalConv(3, dilation=2)
    x = jnp.asarray(_normal(6, 7, 4), jnp.float32)
    p = conv.init(jax.random.PRNGKey(0), x)
    k, b = np.asarray(p["params"]["Conv_0"]["kernel"]), np.asarray(p["params"]["Conv_0"]["bias"])  # [2, 4, 3]
    xp = np.concatenate([np.zeros((2, 4)), np.asarray(x)])
    want = xp[:-2] @ k[0] + xp[2:] @ k[1] + b
    np.testing.assert_allclose(conv.apply(p, x), want, rtol=1e-5, atol=1e-6)


def test_attention_block_by_hand():
    att = AttentionBlock(key_size=4, value_size=3)
    x = jnp.asarray(_normal(7, 5, 6), jnp.float32)
    p = att.init(jax.random.PRNGKey(1), x)["params"]
    lin = lambda name: np.asarray(x) @ np.asarray(p[name]["kernel"]) + np.asarray(p[name]["bias"])  # noqa: E731
    q, k, v = lin("Dense_0"), lin("Dense_1"), lin("Dense_2")
    read = np.zeros((5, 3))
    for i in range(5):
        w = np.exp(q[i] @ k[: i + 1].T / 2.0)
        read[i] = (w / w.sum()) @ v[: i + 1]
    out = np.asarray(att.apply({"params": p}, x))
    np.testing.assert_allclose(out[:, :6], x)
    np.testing.assert_allclose(out[:, 6:], read, rtol=1e-4, atol=1e-5)


def test_snail_channels_and_causality():
    """MetaCURE's sizes: 64 -> 160 -> 192 -> 288 -> 320 channels, 6 dense blocks for 64 positions; position t
    does not see tokens after t."""
    assert tc_depth(64) == 6 and tc_depth(8) == 3
    net = Snail((64, 64, 64), seq_len=64, latent_dim=2)
    tok = jnp.asarray(_normal(8, 2, 65, 27), jnp.float32)
    p = net.init(jax.random.PRNGKey(2), tok)
    assert p["params"]["Dense_3"]["kernel"].shape == (320, 4)
    mu, var = net.apply(p, tok)
    assert mu.shape == (2, 65, 2) and bool(jnp.all(var > 0))
    changed = tok.at[:, 40:].set(7.0)
    mu2, var2 = net.apply(p, changed)
    np.testing.assert_allclose(mu2[:, :40], mu[:, :40], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(var2[:, :40], var[:, :40], rtol=1e-5, atol=1e-6)
    assert not np.allclose(mu2[:, 40:], mu[:, 40:])


@pytest.mark.parametrize("hidden", [(8,), (8, 8)])
def test_lstm_sequence_equals_token_by_token(hidden):
    lstm = Lstm(hidden, 3, jnp.float32)
    p = lstm.init(jax.random.PRNGKey(3), 5)
    tok = jnp.asarray(_normal(9, 6, 5), jnp.float32)
    mu, var = lstm.sequence(p, tok)
    state = lstm.zero_state()
    for t in range(6):
        state = lstm.step(p, state, tok[t])
        m, v = lstm.read(p, state)
        np.testing.assert_allclose(m, mu[t], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(v, var[t], rtol=1e-5, atol=1e-6)
