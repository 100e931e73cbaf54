"""The MetaCURE family's traced hyperparameters: float leaves, so a sweep stacks them and vmaps."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from globex_jax.config import traced_values


@struct.dataclass
class MetaCureHyper:
    reward_scale: jnp.ndarray
    gamma: jnp.ndarray
    tau: jnp.ndarray
    lr_encoder: jnp.ndarray
    lr_q: jnp.ndarray
    lr_v: jnp.ndarray
    lr_policy: jnp.ndarray
    kl_lambda: jnp.ndarray
    intrinsic_weight: jnp.ndarray
    lr_decoder: jnp.ndarray
    lr_oracle: jnp.ndarray
    lr_policy_e: jnp.ndarray
    # GLOBEX-MetaCURE's encoder loss (unused by metacure)
    beta_g: jnp.ndarray
    beta_l: jnp.ndarray
    c_trans: jnp.ndarray
    c_mi: jnp.ndarray
    lr_mi: jnp.ndarray

    @classmethod
    def from_config(cls, cfg, overrides=None) -> MetaCureHyper:
        return cls(**traced_values(cls, cfg, overrides))
