"""compute_dtype: bfloat16 activations and matmul inputs, float32 parameters, optimiser states and losses."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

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


def test_a_bfloat16_update_keeps_float32_parameters_and_adam_states():
    cfg, env = tiny_config(compute_dtype="bfloat16")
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
