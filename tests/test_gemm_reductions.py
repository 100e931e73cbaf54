"""gemm_reductions: GemmDense, nn.Dense's drop-in whose backward sums over the batch rows are GEMMs; the same
parameters, the same function and (up to summation order) the same gradients."""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from globex_jax.config import ConfigError, coerce_value, validate
from globex_jax.networks import GemmDense, HeadDense, Networks, xavier_normal
from tests.conftest import three_updates, tiny_config

K = 5  # input features
SEEDS = 3


def _pair(n, dtype=jnp.float32):
    """nn.Dense and GemmDense of n outputs, a non-zero bias init so the bias takes part in the comparison."""
    kw = {"kernel_init": xavier_normal, "bias_init": nn.initializers.normal(0.5), "dtype": dtype}
    return nn.Dense(n, **kw), GemmDense(n, **kw)


def _loss(module):
    """A scalar of the layer's output with a varying upstream gradient (sin), float32."""
    return lambda p, x: jnp.sum(jnp.sin(module.apply(p, x).astype(jnp.float32)))


def _grads(module, params, x):
    return jax.jit(jax.grad(_loss(module), argnums=(0, 1)))(params, x)


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (path, u), v in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        assert u.shape == v.shape and u.dtype == v.dtype, jax.tree_util.keystr(path)
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v), err_msg=jax.tree_util.keystr(path))


def _assert_trees_close(a, b, rtol, atol):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (path, u), v in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        assert u.shape == v.shape, jax.tree_util.keystr(path)
        np.testing.assert_allclose(np.asarray(u, np.float32), np.asarray(v, np.float32), rtol=rtol, atol=atol,
                                   err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize("n", [1, 3, 8, 20])
@pytest.mark.parametrize("lead", [(16,), (3, 6)])
def test_gemm_dense_is_dense(n, lead):
    dense, gemm = _pair(n)
    x = jax.random.normal(jax.random.PRNGKey(1), lead + (K,))
    params = dense.init(jax.random.PRNGKey(0), x)
    _assert_trees_equal(gemm.init(jax.random.PRNGKey(0), x), params)
    y, y_gemm = dense.apply(params, x), gemm.apply(params, x)
    assert y_gemm.shape == lead + (n,) and y_gemm.dtype == jnp.float32
    if n >= 8:  # the same dot: bit for bit
        np.testing.assert_array_equal(np.asarray(y_gemm), np.asarray(y))
    else:  # a product with the kernel padded to 8 columns
        np.testing.assert_allclose(y_gemm, y, rtol=1e-6, atol=1e-7)
    _assert_trees_close(_grads(gemm, params, x), _grads(dense, params, x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("n", [1, 3, 8, 20])
def test_gemm_dense_under_vmap(n):
    """Per-seed parameters and inputs, the gradient vmapped over seeds as the trainer does, jitted."""
    dense, gemm = _pair(n)
    x = jax.random.normal(jax.random.PRNGKey(1), (SEEDS, 4, 6, K))
    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    params = jax.vmap(lambda k, x: dense.init(k, x))(keys, x)
    _assert_trees_equal(jax.vmap(lambda k, x: gemm.init(k, x))(keys, x), params)
    grad = {m: jax.jit(jax.vmap(jax.grad(_loss(m), argnums=(0, 1)))) for m in (dense, gemm)}
    _assert_trees_close(grad[gemm](params, x), grad[dense](params, x), rtol=1e-5, atol=1e-6)
    # and each seed's slice is that seed's unvmapped gradient
    one = jax.tree.map(lambda a: a[1], params)
    _assert_trees_close(jax.tree.map(lambda a: a[1], grad[gemm](params, x)), _grads(gemm, one, x[1]),
                        rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("n", [1, 20])
def test_gemm_dense_in_bfloat16(n):
    """bfloat16 compute: a bfloat16 result, float32 parameters and gradients, the gradients within bfloat16's
    rounding of the float32 ones (and of nn.Dense's own bfloat16 ones)."""
    dense, gemm = _pair(n, jnp.bfloat16)
    dense32, _ = _pair(n)
    x = jax.random.normal(jax.random.PRNGKey(1), (64, K))
    params = dense.init(jax.random.PRNGKey(0), x)
    _assert_trees_equal(gemm.init(jax.random.PRNGKey(0), x), params)
    assert gemm.apply(params, x).dtype == jnp.bfloat16
    g = _grads(gemm, params, x)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(g))
    g32, g16 = _grads(dense32, params, x), _grads(dense, params, x)
    for ref in (g32, g16):
        for u, v in zip(jax.tree.leaves(g), jax.tree.leaves(ref)):
            scale = float(jnp.abs(v).max())
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=3e-2, atol=3e-2 * scale)


def _networks(pad, gemm, **kw):
    cfg, env = tiny_config(pad_hidden_to=pad, gemm_reductions=gemm, **kw)
    validate(cfg, env)
    return Networks(cfg, env.obs_size, env.action_size, 5)


def _padding(leaf, real_shape):
    """The padded entries of a (possibly padded) leaf, flattened."""
    mask = np.ones(leaf.shape, bool)
    mask[tuple(slice(0, n) for n in real_shape)] = False
    return np.asarray(leaf)[mask]


@pytest.mark.parametrize("pad", [0, 48])
def test_networks_with_gemm_reductions_are_the_same_networks(pad):
    """The flag changes no parameter, output or gradient: the critic, policy, encoder and vCLUB net, with and
    without padding; with padding, the padded units' gradients stay exactly zero."""
    nets, nets_g = _networks(pad, False), _networks(pad, True)
    params = nets.init(jax.random.PRNGKey(0))
    _assert_trees_equal(nets_g.init(jax.random.PRNGKey(0)), params)
    real = nets.init(jax.random.PRNGKey(0)) if not pad else _networks(0, False).init(jax.random.PRNGKey(0))
    L = nets.enc_g.latent_dim
    q_size = nets.obs_size + nets.action_size + nets.z_size
    inputs = {
        "q1": (nets.q, jax.random.normal(jax.random.PRNGKey(1), (2, 9, q_size))),
        "policy": (nets.policy, jax.random.normal(jax.random.PRNGKey(2), (9, nets.obs_size + nets.z_size))),
        "enc_g": (nets.enc_g, jax.random.normal(jax.random.PRNGKey(3), (2, 9, nets.context_size))),
        "club": (nets.club, jax.random.normal(jax.random.PRNGKey(4), (9, L))),
    }
    modules_g = {"q1": nets_g.q, "policy": nets_g.policy, "enc_g": nets_g.enc_g, "club": nets_g.club}

    def loss(module):
        def f(p, x):
            out = jax.tree.leaves(module.apply(p, x))
            return sum(jnp.sum(jnp.sin(o) * (i + 1)) for i, o in enumerate(out))
        return jax.jit(jax.value_and_grad(f, argnums=(0, 1)))

    for name, (module, x) in inputs.items():
        out, out_g = module.apply(params[name], x), modules_g[name].apply(params[name], x)
        _assert_trees_close(out_g, out, rtol=1e-5, atol=1e-6)
        (v, g), (v_g, g_g) = loss(module)(params[name], x), loss(modules_g[name])(params[name], x)
        np.testing.assert_allclose(v_g, v, rtol=1e-5, err_msg=name)
        _assert_trees_close(g_g, g, rtol=1e-5, atol=1e-6)
        if pad and name != "club":  # the vCLUB net is never padded
            grads = jax.tree_util.tree_leaves_with_path(g_g[0])
            for (path, leaf), r in zip(grads, jax.tree.leaves(real[name])):
                assert not _padding(leaf, r.shape).any(), f"{name}{jax.tree_util.keystr(path)}"


def test_gru_encoder_with_gemm_reductions_has_the_same_parameters():
    nets, nets_g = (_networks(0, g, local_encoder="gru") for g in (False, True))
    _assert_trees_equal(nets_g.init(jax.random.PRNGKey(0)), nets.init(jax.random.PRNGKey(0)))


def _reduces(module, params, x):
    """The seed-vmapped parameter gradient's reduce instructions once compiled, and whether its lowering has an
    optimization barrier."""
    grad = jax.jit(jax.vmap(jax.grad(lambda p, x: jnp.sum(jax.tree.leaves(module.apply(p, x))[0] ** 2))))
    lowered = grad.lower(params, x)
    reduces = re.findall(r"= \S+ reduce\(", lowered.compile().as_text())
    return reduces, "optimization_barrier" in lowered.as_text()


def test_the_batch_sums_compile_to_dots():
    """The critic's gradient (hidden biases, the 1-wide output's kernel and bias) has no reduce left on the CPU
    with the flag on, and its ones operands go through the barrier; nn.Dense's has reduces (the check's
    control). (The CPU's simplifier keeps the ones-dot a dot even without the barrier; the GPU's is the one it
    is for.)"""
    nets, nets_g = _networks(0, False), _networks(0, True)
    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    params = jax.vmap(lambda k: nets.init(k)["q1"])(keys)
    x = jax.random.normal(jax.random.PRNGKey(1), (SEEDS, 64, nets.obs_size + nets.action_size + nets.z_size))
    reduces, barrier = _reduces(nets.q, params, x)
    assert reduces and not barrier
    reduces, barrier = _reduces(nets_g.q, params, x)
    assert not reduces and barrier


def test_trainer_updates_match():
    """Three jitted GLOBEX updates (every loss) from the same state with the flag on follow the flag-off run."""
    (s0, m0), (s1, m1) = (three_updates(gemm_reductions=gemm) for gemm in (False, True))
    for k in m0:
        np.testing.assert_allclose(float(m1[k]), float(m0[k]), rtol=1e-4, atol=1e-6, err_msg=k)
    _assert_trees_close(s1.params, s0.params, rtol=1e-4, atol=1e-6)


def test_gemm_reductions_is_validated():
    assert coerce_value("gemm_reductions", "true") is True
    assert coerce_value("gemm_reductions", "false") is False
    for bad in (1, 0, "yes", "true"):
        with pytest.raises(ConfigError, match="gemm_reductions: expected true or false"):
            validate(*tiny_config(gemm_reductions=bad))
    for algo in ("metacure", "globex-metacure"):
        with pytest.raises(ConfigError, match="gemm_reductions"):
            validate(*tiny_config("cheetah-vel-sparse", algo=algo, gemm_reductions=True))
        validate(*tiny_config("cheetah-vel-sparse", algo=algo))
    for algo in ("globex", "pearl"):
        validate(*tiny_config(algo=algo, gemm_reductions=True))


@pytest.mark.parametrize("n", [1, 3, 20])
def test_gemm_head_is_the_head(n):
    """The output layer below float32 (HeadDense) with gemm_reductions: nn.Dense's parameters, a float32 result,
    and the gradients of HeadDense without the flag (float32 kernel and bias sums; the input's in bfloat16) up to
    summation order and bfloat16 rounding."""
    kw = {"kernel_init": xavier_normal, "bias_init": nn.initializers.normal(0.5), "dtype": jnp.bfloat16}
    plain, gemm = HeadDense(n, **kw), HeadDense(n, gemm=True, **kw)
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 64, K))
    params = nn.Dense(n, **kw).init(jax.random.PRNGKey(0), x)
    _assert_trees_equal(plain.init(jax.random.PRNGKey(0), x), params)
    _assert_trees_equal(gemm.init(jax.random.PRNGKey(0), x), params)
    y, y_gemm = plain.apply(params, x), gemm.apply(params, x)
    assert y.dtype == y_gemm.dtype == jnp.float32 and y_gemm.shape == (3, 64, n)
    np.testing.assert_allclose(y_gemm, y, rtol=1e-6, atol=1e-6)
    (gp, gx), (gp_gemm, gx_gemm) = _grads(plain, params, x), _grads(gemm, params, x)
    assert gx.dtype == gx_gemm.dtype == jnp.float32  # x enters as float32 and is cast inside
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves((gp, gp_gemm)))
    _assert_trees_close(gp_gemm, gp, rtol=1e-2, atol=1e-2 * float(jnp.abs(gp["params"]["kernel"]).max()))
    np.testing.assert_allclose(gx_gemm, gx, rtol=2e-2, atol=2e-2 * float(jnp.abs(gx).max()))
    # the bias gradient is the float32 sum of the float32 upstream gradient: the same in both
    np.testing.assert_allclose(gp_gemm["params"]["bias"], gp["params"]["bias"], rtol=1e-5)
