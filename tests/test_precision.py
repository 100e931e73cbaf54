"""compute_dtype: bfloat16 activations and matmul inputs, float32 parameters, optimiser states and losses."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from globex_jax.config import Hyper
from globex_jax.networks import Networks
from globex_jax.trainer import Trainer
from tests.conftest import tiny_config


def _dot_input_dtypes(fn, *args):
    """The dtypes of every dot_general's operands in fn's jaxpr, inner jaxprs included."""
    found = set()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                found.update(str(v.aval.dtype) for v in eqn.invars)
            for p in eqn.params.values():
                for sub in p if isinstance(p, (list, tuple)) else [p]:
                    if hasattr(sub, "jaxpr"):
                        walk(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr)
                    elif hasattr(sub, "eqns"):
                        walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return found


def test_bfloat16_networks_compute_in_bfloat16_and_return_float32():
    cfg, env = tiny_config(compute_dtype="bfloat16")
    nets = Networks(cfg, env.obs_size, env.action_size, 5)
    params = nets.init(jax.random.PRNGKey(0))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))
    x = jax.random.normal(jax.random.PRNGKey(1), (3, env.obs_size + nets.z_size))
    mean, log_std = nets.policy.apply(params["policy"], x)
    assert mean.dtype == jnp.float32 and log_std.dtype == jnp.float32
    assert _dot_input_dtypes(lambda p: nets.policy.apply(p, x), params["policy"]) == {"bfloat16"}
    # float32 gives the float32 reference; bfloat16 is close to it but not equal (it really rounds)
    cfg32, _ = tiny_config()
    ref = Networks(cfg32, env.obs_size, env.action_size, 5).policy.apply(params["policy"], x)[0]
    assert _dot_input_dtypes(lambda p: Networks(cfg32, env.obs_size, env.action_size, 5).policy.apply(p, x),
                             params["policy"]) == {"float32"}
    err = float(jnp.linalg.norm(mean - ref) / jnp.linalg.norm(ref))
    assert 1e-5 < err < 3e-2, err


@pytest.mark.parametrize("scope", ["all", "critics"])
def test_a_bfloat16_update_keeps_float32_parameters_and_adam_states(scope):
    cfg, env = tiny_config(compute_dtype="bfloat16", compute_dtype_scope=scope)
    trainer = Trainer(cfg, env)
    key = jax.random.PRNGKey(0)
    train, test = env.task_banks(key, cfg.num_train_tasks, cfg.num_test_tasks)
    state = jax.jit(trainer.init)(key, train, test)
    state = jax.jit(trainer.write)(state)
    new, metrics = jax.jit(trainer.update)(state, Hyper.from_config(cfg), jax.random.PRNGKey(2))
    for tree in (new.params, new.opt, new.target_v):
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating))
    assert all(np.isfinite(float(v)) and jnp.asarray(v).dtype == jnp.float32 for v in metrics.values())
    moved = [float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(state.params))]
    assert max(moved) > 0
    # the same update in float32 differs: the critics really computed in bfloat16, in either scope
    ref, _ = jax.jit(Trainer(tiny_config()[0], env).update)(state, Hyper.from_config(cfg), jax.random.PRNGKey(2))
    q1_first = ("q1", "params", "MLP_0", "Dense_0", "kernel")
    assert not np.array_equal(np.asarray(_at(new.params, q1_first)), np.asarray(_at(ref.params, q1_first)))


def _at(tree, path):
    """The subtree of a nested dict at a tuple of keys."""
    for k in path:
        tree = tree[k]
    return tree


def _set_head(tree, path, bias_value):
    """tree with the output layer at path (a tuple of keys under "params") given a zero kernel and a constant
    bias: its output is then the bias whatever the input."""
    tree = jax.tree.map(lambda a: a, tree)  # a copy of the nested dicts
    layer = _at(tree["params"], path)
    layer["kernel"] = jnp.zeros_like(layer["kernel"])
    layer["bias"] = jnp.full_like(layer["bias"], bias_value)
    return tree


@pytest.mark.parametrize("gemm", [False, True])
def test_bfloat16_outputs_are_not_rounded_to_bfloat16(gemm):
    """Each network's output layer adds its float32 bias to a float32 product: with a zero output kernel, every
    output is the float32 bias exactly (rounded to bfloat16, 300.3 would read 300.0, and 0.3 0.30078125), and the
    output layers' gradients are float32 sums of float32 upstream gradients."""
    cfg, env = tiny_config(compute_dtype="bfloat16", gemm_reductions=gemm)
    cfg_gru, _ = tiny_config(compute_dtype="bfloat16", gemm_reductions=gemm, local_encoder="gru")
    nets, nets_gru = Networks(cfg, env.obs_size, env.action_size, 5), Networks(cfg_gru, env.obs_size,
                                                                              env.action_size, 5)
    params, params_gru = nets.init(jax.random.PRNGKey(0)), nets_gru.init(jax.random.PRNGKey(0))
    n_rl, n_enc = len(cfg.rl_hidden), len(cfg.encoder_hidden)
    L, W = cfg.latent_dim, nets_gru.hidden_size
    q_in = jax.random.normal(jax.random.PRNGKey(1), (9, env.obs_size + env.action_size + nets.z_size))
    pi_in = jax.random.normal(jax.random.PRNGKey(2), (9, env.obs_size + nets.z_size))
    c = jax.random.normal(jax.random.PRNGKey(3), (9, nets.context_size))
    cases = {  # name: (apply(params) -> the output the head gives, params, the head's path, bias)
        "q1": (lambda p: nets.q.apply(p, q_in), params["q1"], ("MLP_0", f"Dense_{n_rl}"), 300.3),
        "policy mean": (lambda p: nets.policy.apply(p, pi_in)[0], params["policy"], (f"Dense_{n_rl}",), 0.3),
        "enc_g mu": (lambda p: nets.enc_g.apply(p, c)[0], params["enc_g"], ("MLP_0", f"Dense_{n_enc}"), 1.01),
        "club mu": (lambda p: nets.club.apply(p, jnp.ones((9, L)))[0], params["club"], ("Dense_0",), 0.3),
        "gru head mu": (lambda p: nets_gru.enc_l.apply(p, jnp.ones((9, W)), method="head")[0],
                        params_gru["enc_l"], ("out",), 0.3),
    }
    for name, (apply, p, path, value) in cases.items():
        p = _set_head(p, path, value)
        out = apply(p)
        assert out.dtype == jnp.float32, name
        np.testing.assert_array_equal(np.asarray(out), np.full(out.shape, value, np.float32), err_msg=name)
        assert float(jnp.asarray(value, jnp.bfloat16)) != float(np.float32(value))  # the check could fail
        grads = jax.grad(lambda q, f=apply: jnp.sum(f(q) ** 2))(p)
        head = _at(grads["params"], path)
        assert head["bias"].dtype == jnp.float32 and head["kernel"].dtype == jnp.float32, name
        # d/db sum(out^2) = 2 * value * rows for the bias entries of this output (an encoder's first L of its
        # 2 L: mu), in float32 sums of float32 terms
        width = out.shape[-1] if out.ndim > 1 else 1
        np.testing.assert_allclose(np.asarray(head["bias"][:width]), 2 * np.float32(value) * 9, rtol=1e-6,
                                   err_msg=name)


def test_metacure_encoder_heads_are_not_rounded_to_bfloat16():
    """MetaCURE's SNAIL and LSTM encoders in bfloat16: their (mu, raw) head returns the float32 bias exactly for a
    zero kernel (bfloat16 would round 1.01 to 1.0078125)."""
    from globex_jax.algos.metacure.context import Lstm
    from globex_jax.algos.metacure.snail import Snail

    snail = Snail((8, 8), 4, 2, dtype=jnp.bfloat16)
    tokens = jax.random.normal(jax.random.PRNGKey(1), (3, 4, 5))
    p = _set_head(snail.init(jax.random.PRNGKey(0), tokens), ("Dense_2",), 1.01)
    mu, _ = snail.apply(p, tokens)
    np.testing.assert_array_equal(np.asarray(mu), np.full(mu.shape, 1.01, np.float32))
    lstm = Lstm((8, 8), 2, jnp.bfloat16)
    p = lstm.init(jax.random.PRNGKey(0), 5)
    p["head"] = _set_head(p["head"], (), 1.01)
    mu, _ = lstm.sequence(p, tokens)
    assert mu.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(mu), np.full(mu.shape, 1.01, np.float32))


@pytest.mark.parametrize("scope, low", [("all", {"enc_g", "enc_l", "dec", "club", "policy", "q", "v"}),
                                        ("rl", {"policy", "q", "v"}), ("critics", {"q", "v"})])
def test_compute_dtype_scope_picks_the_networks_that_compute_in_bfloat16(scope, low):
    """compute_dtype_scope: the named networks multiply in bfloat16, every other one in float32 (its dots' inputs
    are float32), with the same float32 parameters from the same key."""
    cfg, env = tiny_config(compute_dtype="bfloat16", compute_dtype_scope=scope)
    nets = Networks(cfg, env.obs_size, env.action_size, 5)
    params = nets.init(jax.random.PRNGKey(0))
    ref = Networks(tiny_config()[0], env.obs_size, env.action_size, 5).init(jax.random.PRNGKey(0))
    assert jax.tree.structure(params) == jax.tree.structure(ref)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(ref)))
    L = cfg.latent_dim
    c = jax.random.normal(jax.random.PRNGKey(3), (4, nets.context_size))
    applies = {
        "enc_g": (lambda p: nets.enc_g.apply(p, c), params["enc_g"]),
        "enc_l": (lambda p: nets.enc_l.apply(p, c), params["enc_l"]),
        "dec": (lambda p: nets.dec.apply(p, jnp.ones((4, 2 * L))), params["dec"]),
        "club": (lambda p: nets.club.apply(p, jnp.ones((4, L))), params["club"]),
        "policy": (lambda p: nets.policy.apply(p, jnp.ones((4, env.obs_size + nets.z_size))), params["policy"]),
        "q": (lambda p: nets.q.apply(p, jnp.ones((4, env.obs_size + env.action_size + nets.z_size))),
              params["q1"]),
        "v": (lambda p: nets.v.apply(p, jnp.ones((4, env.obs_size + nets.z_size))), params["v"]),
    }
    for name, (apply, p) in applies.items():
        want = {"bfloat16"} if name in low else {"float32"}
        assert _dot_input_dtypes(apply, p) == want, (scope, name)
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(apply(p))), (scope, name)


@pytest.mark.parametrize("overrides, match", [
    (dict(compute_dtype_scope="critics"), "compute_dtype_scope: .*needs compute_dtype=bfloat16"),
    (dict(compute_dtype_scope="everything", compute_dtype="bfloat16"), "compute_dtype_scope: got 'everything'"),
    (dict(algo="metacure", compute_dtype_scope="rl", compute_dtype="bfloat16"),
     "compute_dtype_scope: metacure's networks all compute in compute_dtype"),
])
def test_compute_dtype_scope_is_validated(overrides, match):
    from globex_jax.config import ConfigError, validate

    with pytest.raises(ConfigError, match=match):
        validate(*tiny_config(**overrides))
