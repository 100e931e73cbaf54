"""The MetaCURE family's networks beside its context model (SPEC_METACURE section 1): the exploitation policy pi
and its critics, the exploration policy pi_e and its critics, the belief-conditioned predictors D_r and D_s, and
the task oracles B_r and B_s. The policies and critics are the project's modules (globex_jax/networks.py), so
their initialisation is the project's (Xavier), not rlkit's.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from globex_jax.networks import MLP, Policy, Scalar

# MetaWorld's one-hot oracle is 64x3 in MetaCURE (SPEC_METACURE section 1); the per-task oracles are rl_hidden.
ONE_HOT_ORACLE_HIDDEN = (64, 64, 64)


class Trunk(nn.Module):
    """Dense + ReLU per width: [..., D] -> [..., hidden[-1]] (MetaCURE's per-token MLP)."""

    hidden: Sequence[int]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        for w in self.hidden:
            x = nn.relu(nn.Dense(w, dtype=self.dtype)(x))
        return x


class MetaCureNetworks:
    """Module definitions and parameter init. One Policy/Scalar definition serves pi and pi_e (and their critics):
    their parameters differ in input width (z_size against belief_size)."""

    def __init__(self, cfg, obs_size: int, action_size: int, z_size: int, belief_size: int, num_tasks: int,
                 dtype=jnp.float32):
        self.cfg, self.O, self.A = cfg, obs_size, action_size
        self.z_size, self.belief_size, self.num_tasks = z_size, belief_size, num_tasks
        self.policy = Policy(cfg.rl_hidden, action_size, dtype=dtype)
        self.scalar = Scalar(cfg.rl_hidden, dtype=dtype)
        self.dec_r = MLP(cfg.rl_hidden, 1, dtype=dtype)
        self.dec_s = MLP(cfg.rl_hidden, obs_size, dtype=dtype)
        self.per_task = cfg.oracle == "per_task"
        hidden = cfg.rl_hidden if self.per_task else ONE_HOT_ORACLE_HIDDEN
        self.oracle_r = MLP(hidden, 1, dtype=dtype)
        self.oracle_s = MLP(hidden, obs_size, dtype=dtype)

    def init(self, key) -> dict:
        """pi, Q1, Q2, V on [s, z]; pi_e, Q1_e, Q2_e, V_e on [s, b]; D_r, D_s on [b, s, a]; the oracles (stacked
        over training tasks for per_task). Every network has its own key, so Q1 and Q2 start independent."""
        ks = jax.random.split(key, 12)
        s, a = jnp.zeros((1, self.O)), jnp.zeros((1, self.A))
        z, b = jnp.zeros((1, self.z_size)), jnp.zeros((1, self.belief_size))
        cat = lambda *x: jnp.concatenate(x, -1)  # noqa: E731
        params = {
            "policy": self.policy.init(ks[0], cat(s, z)),
            "q1": self.scalar.init(ks[1], cat(s, a, z)),
            "q2": self.scalar.init(ks[2], cat(s, a, z)),
            "v": self.scalar.init(ks[3], cat(s, z)),
            "policy_e": self.policy.init(ks[4], cat(s, b)),
            "q1_e": self.scalar.init(ks[5], cat(s, a, b)),
            "q2_e": self.scalar.init(ks[6], cat(s, a, b)),
            "v_e": self.scalar.init(ks[7], cat(s, b)),
            "dec_r": self.dec_r.init(ks[8], cat(b, s, a)),
            "oracle_r": self._init_oracle(self.oracle_r, ks[9]),
        }
        if self.cfg.consider_dynamics:
            params["dec_s"] = self.dec_s.init(ks[10], cat(b, s, a))
            params["oracle_s"] = self._init_oracle(self.oracle_s, ks[11])
        return params

    def _init_oracle(self, net, key):
        if self.per_task:
            x = jnp.zeros((1, self.O + self.A))
            return jax.vmap(lambda k: net.init(k, x))(jax.random.split(key, self.num_tasks))
        return net.init(key, jnp.zeros((1, self.num_tasks + self.O + self.A)))

    def oracle(self, net, params, tasks, obs, action):
        """B(task, s, a) of each row: params for the rows' tasks [M] (per_task: the stacked parameters, or one
        task's when tasks is a scalar) and rows obs [M, N, O], action [M, N, A] -> [M, N, out]."""
        if self.per_task:
            sa = jnp.concatenate([obs, action], -1)
            if jnp.ndim(tasks) == 0:
                return net.apply(params, sa)
            return jax.vmap(net.apply)(jax.tree.map(lambda p: p[tasks], params), sa)
        hot = jax.nn.one_hot(tasks, self.num_tasks)
        hot = jnp.broadcast_to(hot[..., None, :], obs.shape[:-1] + (self.num_tasks,))
        return net.apply(params, jnp.concatenate([hot, obs, action], -1))
