"""pad_hidden_to: hidden widths rounded up with inert zero units, the same function and the same updates."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from globex_jax.config import ConfigError, validate
from globex_jax.networks import Networks, padded
from tests.conftest import three_updates, tiny_config

PAD = 24  # the tiny preset's widths (16, 32, ...) are not multiples of it, so every hidden layer grows


def _split(padded_leaf, leaf):
    """The real block of a padded leaf (its leading corner of the unpadded shape) and the rest, flattened."""
    real = padded_leaf[tuple(slice(0, n) for n in leaf.shape)]
    mask = np.ones(padded_leaf.shape, bool)
    mask[tuple(slice(0, n) for n in leaf.shape)] = False
    return np.asarray(real), np.asarray(padded_leaf)[mask]


def _pairs(a, b):
    return zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b))


def test_padded_widths():
    assert [padded(w, 8) for w in (300, 304, 200, 1)] == [304, 304, 200, 8]
    assert padded(300, 64) == 320 and padded(300, 0) == 300


def test_padded_networks_start_from_the_unpadded_values_and_compute_the_same_function():
    cfg, env = tiny_config()
    cfg_p, _ = tiny_config(pad_hidden_to=PAD)
    nets, nets_p = (Networks(c, env.obs_size, env.action_size, 5) for c in (cfg, cfg_p))
    params, params_p = (n.init(jax.random.PRNGKey(0)) for n in (nets, nets_p))
    grew = 0
    for (path, lp), l in _pairs(params_p, params):
        real, rest = _split(lp, l)
        np.testing.assert_array_equal(real, np.asarray(l), err_msg=jax.tree_util.keystr(path))
        assert not rest.any(), jax.tree_util.keystr(path)
        grew += lp.shape != l.shape
    assert grew >= 10  # every hidden kernel and bias of the padded networks (the vCLUB net and outputs stay)
    x = jax.random.normal(jax.random.PRNGKey(1), (7, env.obs_size + nets.z_size))
    for a, b in zip(nets.policy.apply(params["policy"], x), nets_p.policy.apply(params_p["policy"], x)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    xq = jax.random.normal(jax.random.PRNGKey(2), (7, env.obs_size + env.action_size + nets.z_size))
    np.testing.assert_allclose(nets.q.apply(params["q1"], xq), nets_p.q.apply(params_p["q1"], xq), rtol=1e-5,
                               atol=1e-6)


@pytest.mark.parametrize("algo", ["globex", pytest.param("pearl", marks=pytest.mark.slow)])
def test_padded_updates_match_and_keep_the_extra_units_at_zero(algo):
    """Three fused updates from the same initial state: the real blocks follow the unpadded run, the padded
    units' weights, biases and Adam moments stay exactly zero."""
    runs = {pad: three_updates(algo=algo, pad_hidden_to=pad) for pad in (0, PAD)}
    (s0, m0), (sp, mp) = runs[0], runs[PAD]
    for k in m0:
        np.testing.assert_allclose(float(mp[k]), float(m0[k]), rtol=2e-3, atol=1e-4, err_msg=k)
    for tree_p, tree in ((sp.params, s0.params), (sp.opt, s0.opt), (sp.target_v, s0.target_v)):
        for (path, lp), l in _pairs(tree_p, tree):
            if not jnp.issubdtype(l.dtype, jnp.floating) or l.ndim == 0:
                continue
            real, rest = _split(lp, l)
            assert not rest.any(), jax.tree_util.keystr(path)
            np.testing.assert_allclose(real, np.asarray(l), rtol=2e-3, atol=2e-5, err_msg=jax.tree_util.keystr(path))


def test_pad_hidden_to_is_validated():
    for bad in (-8, 2.5, True):
        with pytest.raises(ConfigError, match="pad_hidden_to"):
            validate(*tiny_config(pad_hidden_to=bad))
    with pytest.raises(ConfigError, match="pad_hidden_to"):
        validate(*tiny_config("cheetah-vel-sparse", algo="metacure", pad_hidden_to=8))
    validate(*tiny_config(pad_hidden_to=8))
