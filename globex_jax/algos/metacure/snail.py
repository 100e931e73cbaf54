"""SNAIL's building blocks (Mishra et al., "A Simple Neural Attentive Meta-Learner", ICLR 2018), written from
the paper's description, and the SNAIL context encoder MetaCURE uses on the cheetah (SPEC_METACURE section 1).

Every block is causal: position t of the output depends on positions 0..t of the input only, so one pass over a
padded sequence gives every prefix's output at once. Inputs are [..., T, features].
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from globex_jax.networks import VAR_FLOOR, layer_cls

# MetaCURE's sizes (SPEC_METACURE section 1): 16 filters per dense block, keys and values of 32.
FILTERS = 16
KEY_SIZE = 32
VALUE_SIZE = 32


def tc_depth(seq_len: int) -> int:
    """Dense blocks in a TC block: ceil(log2(seq_len)), dilations 1, 2, ..., so that the receptive field covers
    seq_len positions."""
    return math.ceil(math.log2(max(seq_len, 2)))


class CausalConv(nn.Module):
    """A kernel-2 convolution over time with dilation d and left zero-padding: out[t] = W0 x[t - d] + W1 x[t] + b."""

    features: int
    dilation: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        return nn.Conv(self.features, (2,), padding=[(self.dilation, 0)], kernel_dilation=(self.dilation,),
                       dtype=self.dtype)(x)


class DenseBlock(nn.Module):
    """concat(x, tanh(conv_f(x)) * sigmoid(conv_g(x))): a gated causal convolution appended to its input."""

    filters: int
    dilation: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        f = jnp.tanh(CausalConv(self.filters, self.dilation, self.dtype)(x))
        g = jax.nn.sigmoid(CausalConv(self.filters, self.dilation, self.dtype)(x))
        return jnp.concatenate([x, (f * g).astype(x.dtype)], axis=-1)


class TCBlock(nn.Module):
    """tc_depth(seq_len) dense blocks with dilations 1, 2, 4, ...: adds tc_depth * filters channels."""

    seq_len: int
    filters: int = FILTERS
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        for i in range(tc_depth(self.seq_len)):
            x = DenseBlock(self.filters, 2**i, self.dtype)(x)
        return x


class AttentionBlock(nn.Module):
    """Causal soft attention: position i reads softmax_j<=i(q_i . k_j / sqrt(key_size)) v_j, appended to its
    input (adds value_size channels)."""

    key_size: int = KEY_SIZE
    value_size: int = VALUE_SIZE
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dense = lambda w: nn.Dense(w, dtype=self.dtype)  # noqa: E731
        q, k, v = dense(self.key_size)(x), dense(self.key_size)(x), dense(self.value_size)(x)
        logits = jnp.einsum("...ik,...jk->...ij", q, k).astype(jnp.float32) / math.sqrt(self.key_size)
        T = x.shape[-2]
        causal = jnp.tril(jnp.ones((T, T), bool))
        logits = jnp.where(causal, logits, -jnp.inf)
        read = jnp.einsum("...ij,...jv->...iv", jax.nn.softmax(logits, axis=-1).astype(v.dtype), v)
        return jnp.concatenate([x, read], axis=-1)


class Snail(nn.Module):
    """MetaCURE's SNAIL encoder: tokens [..., T, C] -> per position (mu, var) [..., T, L].

    A per-token ReLU MLP (`hidden`, C-64-64-64 in MetaCURE), then TC -> attention -> TC -> attention and a
    linear layer to (mu, raw); var = softplus(raw), floored at the project's 1e-7. `seq_len` sets the TC depth
    (MetaCURE: its context length, 64); any sequence length runs, causally.
    """

    hidden: Sequence[int]
    seq_len: int
    latent_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens):
        x = tokens
        for w in self.hidden:
            x = nn.relu(nn.Dense(w, dtype=self.dtype)(x))
        x = TCBlock(self.seq_len, dtype=self.dtype)(x)
        x = AttentionBlock(dtype=self.dtype)(x)
        x = TCBlock(self.seq_len, dtype=self.dtype)(x)
        x = AttentionBlock(dtype=self.dtype)(x)
        head = layer_cls(self.dtype, gemm=False, head=True)  # a float32 output, named as the nn.Dense it was
        out = head(2 * self.latent_dim, dtype=self.dtype, name=f"Dense_{len(self.hidden)}")(x).astype(jnp.float32)
        mu, raw = jnp.split(out, 2, axis=-1)
        return mu, jnp.maximum(jax.nn.softplus(raw), VAR_FLOOR)
