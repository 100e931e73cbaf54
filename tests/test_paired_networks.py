"""paired_critics and paired_encoders: networks of one architecture applied as one vmapped network over their
stacked parameters (Q1 and Q2; q_g, q_l and q_l's prior), and one network's applies on several inputs as one
apply; the same parameter tree, the same values and (up to summation order) the same gradients and updates as
the separate applies."""

from __future__ import annotations

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

from globex_jax.config import ConfigError, coerce_value, validate
from tests.conftest import TinySetup, three_updates, tiny_config
from tests.test_gemm_reductions import _assert_trees_close


def _q_setup(**overrides):
    t = TinySetup(**overrides)
    return t.trainer, t.state.params


def _first_kernel(q):
    leaves = jax.tree_util.tree_leaves_with_path(q)
    return next(v for p, v in leaves if "kernel" in jax.tree_util.keystr(p))


@pytest.mark.parametrize("extra", [{}, {"gemm_reductions": True, "pad_hidden_to": 8}])
def test_paired_apply_is_the_two_applies(extra):
    """Values and gradients (each network's parameters and the shared input) of a loss of Q1 and Q2."""
    (t0, params), (t1, _) = _q_setup(**extra), _q_setup(paired_critics=True, **extra)
    d = _first_kernel(params["q1"]).shape[0]
    sa = jax.random.normal(jax.random.PRNGKey(3), (2, 7, d))

    def loss(trainer):
        def f(q, sa):
            q1, q2 = trainer.q_pair(q, sa)
            return jnp.sum(jnp.sin(q1)) + jnp.sum(jnp.cos(q2) * q2), (q1, q2)
        return jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))

    q = {"q1": params["q1"], "q2": params["q2"]}
    (v0, out0), g0 = loss(t0)(q, sa)
    (v1, out1), g1 = loss(t1)(q, sa)
    assert out1[0].shape == out0[0].shape == (2, 7)
    np.testing.assert_allclose(np.asarray(out1), np.asarray(out0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-6)
    # the networks differ, so a mix-up of Q1 and Q2 (or of their gradients) shows
    assert not np.allclose(np.asarray(out0[0]), np.asarray(out0[1]))
    _assert_trees_close(g1, g0, rtol=1e-5, atol=1e-6)


def test_trainer_updates_match():
    """Three jitted GLOBEX updates (every loss) from the same state follow the unpaired run to float32 rounding."""
    (s0, m0), (s1, m1) = (three_updates(paired_critics=paired) for paired in (False, True))
    for k in m0:
        np.testing.assert_allclose(float(m1[k]), float(m0[k]), rtol=1e-4, atol=1e-5, err_msg=k)
    _assert_trees_close(s1.params, s0.params, rtol=1e-4, atol=1e-5)
    _assert_trees_close(s1.target_v, s0.target_v, rtol=1e-4, atol=1e-5)


def test_pearl_updates_match():
    (s0, m0), (s1, m1) = (three_updates(algo="pearl", paired_critics=paired) for paired in (False, True))
    for k in m0:
        np.testing.assert_allclose(float(m1[k]), float(m0[k]), rtol=1e-4, atol=1e-5, err_msg=k)
    _assert_trees_close(s1.params, s0.params, rtol=1e-4, atol=1e-5)


def _dots(**overrides) -> int:
    """dot_general equations in the jaxpr of one GLOBEX update (a tiny point-robot config)."""
    t = TinySetup(**overrides)
    jaxpr = jax.make_jaxpr(t.trainer.update)(t.state, t.hyper, jax.random.PRNGKey(0))

    def count(j):
        n = 0
        for e in j.eqns:
            n += e.primitive.name == "dot_general"
            for sub in jax.extend.core.jaxprs_in_params(e.params):
                n += count(sub)
        return n

    return count(jaxpr.jaxpr)


def test_pairing_merges_the_matmuls():
    """Each option takes matmuls out of the update: the pairs' layers run as one (batched) product."""
    base = _dots()
    assert _dots(paired_critics=True) < base
    assert _dots(paired_encoders=True) < base
    assert _dots(paired_critics=True, paired_encoders=True) < min(_dots(paired_critics=True),
                                                                  _dots(paired_encoders=True))


@pytest.mark.parametrize("extra", [  # the two other settings in the slow tier
    {}, pytest.param({"local_prior": "normal", "local_init": "normal"}, marks=pytest.mark.slow),
    pytest.param({"sample_local_embedding": False, "gemm_reductions": True}, marks=pytest.mark.slow)])
def test_paired_encoders_updates_match(extra):
    """Three jitted GLOBEX updates (every loss) from the same state follow the unpaired run to float32 rounding."""
    (s0, m0), (s1, m1) = (three_updates(paired_encoders=paired, **extra) for paired in (False, True))
    for k in m0:
        np.testing.assert_allclose(float(m1[k]), float(m0[k]), rtol=1e-4, atol=1e-5, err_msg=k)
    _assert_trees_close(s1.params, s0.params, rtol=1e-4, atol=1e-5)


def test_paired_encoders_is_validated():
    assert coerce_value("paired_encoders", "true") is True
    with pytest.raises(ConfigError, match="paired_encoders: expected true or false"):
        validate(*tiny_config(paired_encoders="yes"))
    with pytest.raises(ConfigError, match="paired_encoders: pairs GLOBEX's two MLP encoders.*algo=pearl"):
        validate(*tiny_config(algo="pearl", paired_encoders=True))
    with pytest.raises(ConfigError, match="paired_encoders: .*local_encoder=gru"):
        validate(*tiny_config(local_encoder="gru", paired_encoders=True))
    for algo in ("metacure", "globex-metacure"):
        with pytest.raises(ConfigError, match="paired_encoders"):
            validate(*tiny_config("cheetah-vel-sparse", algo=algo, paired_encoders=True))
    validate(*tiny_config(paired_encoders=True, paired_critics=True, gemm_reductions=True, pad_hidden_to=8))


def test_paired_critics_is_validated():
    assert coerce_value("paired_critics", "true") is True
    for bad in (1, "yes"):
        with pytest.raises(ConfigError, match="paired_critics: expected true or false"):
            validate(*tiny_config(paired_critics=bad))
    with pytest.raises(ConfigError, match="paired_critics: the fused kernels"):
        validate(*tiny_config(paired_critics=True, fused_critics=True, compute_dtype="bfloat16", pad_hidden_to=64))
    for algo in ("metacure", "globex-metacure"):
        with pytest.raises(ConfigError, match="paired_critics"):
            validate(*tiny_config("cheetah-vel-sparse", algo=algo, paired_critics=True))
    for algo in ("globex", "pearl"):
        validate(*tiny_config(algo=algo, paired_critics=True, compute_dtype="bfloat16", pad_hidden_to=64,
                              gemm_reductions=True))
