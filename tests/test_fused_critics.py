"""fused_critics: the critics' MLPs as fused Pallas kernels (globex_jax/kernels.py). On this CPU the kernels run
in Pallas's interpreter, the same arithmetic as the compiled ones; the GPU's lowering is checked by lowering the
compiled kernels for CUDA here (Pallas to Triton), which runs no GPU code."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.speed import matmul_flops
from globex_jax import kernels
from globex_jax.config import ConfigError, coerce_value, validate
from globex_jax.networks import Networks
from tests.conftest import three_updates, tiny_config
from tests.test_gemm_reductions import _assert_trees_close, _assert_trees_equal

SEEDS = 2


def _params(key, d, hidden):
    """Float32 kernels and biases of an MLP d -> hidden... -> 1 (nn.Dense's layout), non-zero biases."""
    ks, bs = [], []
    fan = d
    for w in list(hidden) + [1]:
        k1, k2, key = jax.random.split(key, 3)
        ks.append(jax.random.normal(k1, (fan, w)) / np.sqrt(fan))
        bs.append(0.1 * jax.random.normal(k2, (w,)))
        fan = w
    return ks, bs


def _reference(x, ks, bs):
    """The same MLP in float32, layer by layer."""
    h = x.astype(jnp.float32)
    for k, b in zip(ks[:-1], bs[:-1]):
        h = jnp.maximum(h @ k + b, 0.0)
    return (h @ ks[-1] + bs[-1])[..., 0]


def _value_and_grads(f, x, ks, bs, dtype):
    loss = lambda x, ks, bs: jnp.sum(jnp.sin(3.0 * f(x.astype(dtype), ks, bs)))  # noqa: E731
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(x, ks, bs)


@pytest.fixture(autouse=True)
def _highest():
    with jax.default_matmul_precision("highest"):
        yield


@pytest.mark.parametrize("lead,d,hidden", [((3, 50), 37, (128, 192, 64)), ((64,), 16, (64,)), ((5,), 70, (64, 64))])
def test_fused_mlp_is_the_mlp_in_float32(lead, d, hidden):
    """Outputs and every gradient (input, kernels, biases) of the kernels against the layer-by-layer MLP: rows
    that do not fill a block, an input width that is no power of two, one to three hidden layers."""
    ks, bs = _params(jax.random.PRNGKey(0), d, hidden)
    x = jax.random.normal(jax.random.PRNGKey(1), lead + (d,))
    y = jax.jit(kernels.fused_mlp)(x, ks, bs)
    assert y.shape == lead and y.dtype == jnp.float32
    np.testing.assert_allclose(y, _reference(x, ks, bs), rtol=1e-5, atol=1e-5)
    (v, g), (v_ref, g_ref) = (_value_and_grads(f, x, ks, bs, jnp.float32) for f in (kernels.fused_mlp, _reference))
    np.testing.assert_allclose(v, v_ref, rtol=1e-5)
    _assert_trees_close(g, g_ref, rtol=1e-4, atol=1e-5)


def test_fused_mlp_under_vmap():
    """Per-seed parameters and inputs, vmapped and jitted as the trainer runs them: each seed's slice is that
    seed's own result."""
    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    ks, bs = jax.vmap(lambda k: _params(k, 20, (64, 128)))(keys)
    x = jax.random.normal(jax.random.PRNGKey(1), (SEEDS, 4, 30, 20))
    grad = jax.vmap(lambda x, ks, bs: _value_and_grads(kernels.fused_mlp, x, ks, bs, jnp.float32))
    (v, g), (v_ref, g_ref) = grad(x, ks, bs), jax.vmap(
        lambda x, ks, bs: _value_and_grads(_reference, x, ks, bs, jnp.float32))(x, ks, bs)
    np.testing.assert_allclose(v, v_ref, rtol=1e-5)
    _assert_trees_close(g, g_ref, rtol=1e-4, atol=1e-5)
    one = _value_and_grads(kernels.fused_mlp, x[1], *jax.tree.map(lambda a: a[1], (ks, bs)), jnp.float32)
    # The interpreter (CPU) gives the slice exactly; on a GPU the weight gradients are XLA GEMMs, batched over the
    # seeds under vmap, whose float32 sums may run in another order (measured on an H100: 3.3e-6 relative, one
    # element in 8192).
    tight = jax.default_backend() != "gpu"
    _assert_trees_close(jax.tree.map(lambda a: a[1], (v, g)), one, rtol=1e-6 if tight else 1e-5,
                        atol=1e-7 if tight else 1e-6)


def test_fused_mlp_in_bfloat16_is_within_rounding():
    """bfloat16 inputs: float32 outputs and gradients, as close to the float32 MLP as the layer-by-layer MLP in
    bfloat16 is (XLA's own bfloat16 program, the path with the flag off), within a small factor."""
    ks, bs = _params(jax.random.PRNGKey(0), 24, (128, 128, 128))
    x = jax.random.normal(jax.random.PRNGKey(1), (256, 24))

    def xla_bf16(x, ks, bs):
        h = x
        for k, b in zip(ks[:-1], bs[:-1]):
            h = jnp.maximum(h @ k.astype(x.dtype) + b.astype(x.dtype), 0)
        return (h @ ks[-1].astype(x.dtype) + bs[-1].astype(x.dtype)).astype(jnp.float32)[..., 0]

    ref = _value_and_grads(_reference, x, ks, bs, jnp.float32)
    fused = _value_and_grads(kernels.fused_mlp, x, ks, bs, jnp.bfloat16)
    xla = _value_and_grads(xla_bf16, x, ks, bs, jnp.bfloat16)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(fused))
    for (path, f), r, b in zip(jax.tree_util.tree_leaves_with_path(fused), jax.tree.leaves(ref),
                               jax.tree.leaves(xla)):
        err, err_xla = float(jnp.max(jnp.abs(f - r))), float(jnp.max(jnp.abs(b - r)))
        scale = float(jnp.max(jnp.abs(r)))
        assert err <= 2.0 * err_xla + 1e-3 * scale, (jax.tree_util.keystr(path), err, err_xla)


def _networks(fused, **kw):
    cfg, env = tiny_config(pad_hidden_to=64, compute_dtype="bfloat16", fused_critics=fused, **kw)
    validate(cfg, env)
    return Networks(cfg, env.obs_size, env.action_size, 5)


@pytest.mark.slow  # an option off by default (slower on the GPUs measured); the kernels' own tests stay in make test
def test_networks_with_fused_critics_are_the_same_networks():
    """The flag changes no parameter; the critics' outputs and gradients agree with flax's bfloat16 MLP within
    bfloat16's rounding; the padded units' gradients stay exactly zero."""
    nets, nets_f = _networks(False), _networks(True)
    params = nets.init(jax.random.PRNGKey(0))
    _assert_trees_equal(nets_f.init(jax.random.PRNGKey(0)), params)
    cfg0, env0 = tiny_config()  # the unpadded networks: the real block of each padded leaf
    real = Networks(cfg0, env0.obs_size, env0.action_size, 5).init(jax.random.PRNGKey(0))
    d = nets.obs_size + nets.action_size + nets.z_size
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 40, d))
    for name in ("q1", "v"):
        module, module_f = (n.q if name == "q1" else n.v for n in (nets, nets_f))
        xin = x if name == "q1" else x[..., nets.action_size:]
        y, y_f = module.apply(params[name], xin), module_f.apply(params[name], xin)
        assert y_f.shape == y.shape and y_f.dtype == jnp.float32
        scale = float(jnp.abs(y).max())
        np.testing.assert_allclose(y_f, y, atol=3e-2 * scale)
        loss = lambda m: jax.jit(jax.grad(lambda p, x: jnp.sum(jnp.sin(m.apply(p, x))), argnums=(0, 1)))  # noqa
        g, g_f = loss(module)(params[name], xin), loss(module_f)(params[name], xin)
        for (path, u), v in zip(jax.tree_util.tree_leaves_with_path(g_f), jax.tree.leaves(g)):
            assert u.dtype == v.dtype and u.shape == v.shape
            np.testing.assert_allclose(u, v, atol=5e-2 * float(jnp.abs(v).max()) + 1e-6,
                                       err_msg=f"{name}{jax.tree_util.keystr(path)}")
        for (path, leaf), r in zip(jax.tree_util.tree_leaves_with_path(g_f[0]), jax.tree.leaves(real[name])):
            mask = np.ones(leaf.shape, bool)
            mask[tuple(slice(0, n) for n in r.shape)] = False
            assert not np.asarray(leaf)[mask].any(), f"{name}{jax.tree_util.keystr(path)}"


def test_the_compiled_kernels_lower_for_the_gpu():
    """The seed-vmapped critic gradient with the compiled kernels lowers for CUDA on this CPU machine: Pallas's
    Triton lowering accepts the kernels' shapes (power-of-two tiles of 320-wide layers) and emits the forward and
    the backward kernel as Triton calls, the seeds in the grid."""
    ks, bs = _params(jax.random.PRNGKey(0), 37, (320, 320, 320))
    x = jnp.zeros((SEEDS, 16, 256, 37))
    stack = lambda a: jnp.stack([a] * SEEDS)  # noqa: E731
    ks, bs = jax.tree.map(stack, ks), jax.tree.map(stack, bs)
    f = jax.vmap(jax.grad(lambda x, ks, bs: jnp.sum(kernels.fused_mlp(x.astype(jnp.bfloat16), ks, bs) ** 2),
                          argnums=(0, 1, 2)))
    before, kernels.INTERPRET = kernels.INTERPRET, False
    try:
        text = jax.jit(f).trace(x, ks, bs).lower(lowering_platforms=("cuda",)).as_text()
    finally:
        kernels.INTERPRET = before
    calls = re.findall(r"custom_call @__gpu\$xla\.gpu\.triton\(.*grid_x = (\d+) : i32, grid_y = (\d+)", text)
    assert [tuple(map(int, c)) for c in calls] == [(16 * 256 // kernels.BLOCK_ROWS, SEEDS)] * 2


def test_the_matmul_count_enters_the_kernels():
    """experiments.speed's matmul count counts a kernel's products times its grid: the forward pass is the MLP's
    products at the padded input width (the 1-wide output is a row sum in the kernel)."""
    ks, bs = _params(jax.random.PRNGKey(0), 40, (128, 128))
    x = jnp.ones((256, 40), jnp.bfloat16)
    assert matmul_flops(kernels.fused_mlp, x, ks, bs) == 2 * 256 * (64 * 128 + 128 * 128)


def test_fused_mlp_refuses_what_it_cannot_run():
    ks, bs = _params(jax.random.PRNGKey(0), 8, (96,))
    with pytest.raises(ValueError, match="multiples of 64"):
        kernels.fused_mlp(jnp.ones((4, 8)), ks, bs)
    ks, bs = _params(jax.random.PRNGKey(0), 8, (64, 2))
    with pytest.raises(ValueError, match="multiples of 64"):
        kernels.fused_mlp(jnp.ones((4, 8)), ks, bs)


@pytest.mark.slow
def test_trainer_updates_match():
    """Three jitted GLOBEX updates (every loss) from the same state with the flag on follow the flag-off run
    within bfloat16's rounding."""
    (s0, m0), (s1, m1) = (three_updates(pad_hidden_to=64, compute_dtype="bfloat16", fused_critics=fused)
                          for fused in (False, True))
    for k in m0:
        np.testing.assert_allclose(float(m1[k]), float(m0[k]), rtol=5e-2, atol=2e-2, err_msg=k)
    # Adam's first steps move each weight by about the learning rate whatever its gradient's size, so the runs
    # part by a few learning rates where bfloat16 rounding flips a small gradient's sign
    _assert_trees_close(s1.params, s0.params, rtol=0, atol=1e-2)


def test_fused_critics_is_validated():
    assert coerce_value("fused_critics", "true") is True
    for bad in (1, "yes"):
        with pytest.raises(ConfigError, match="fused_critics: expected true or false"):
            validate(*tiny_config(fused_critics=bad))
    with pytest.raises(ConfigError, match="fused_critics: .*compute_dtype=bfloat16"):
        validate(*tiny_config(fused_critics=True, pad_hidden_to=64))
    with pytest.raises(ConfigError, match="fused_critics: .*multiple of 64.*pad_hidden_to=64"):
        validate(*tiny_config(fused_critics=True, compute_dtype="bfloat16"))
    for algo in ("metacure", "globex-metacure"):
        with pytest.raises(ConfigError, match="fused_critics"):
            validate(*tiny_config("cheetah-vel-sparse", algo=algo, fused_critics=True))
    for algo in ("globex", "pearl"):
        validate(*tiny_config(algo=algo, fused_critics=True, compute_dtype="bfloat16", pad_hidden_to=64))
