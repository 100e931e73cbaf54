"""Flax modules: encoders, decoder, vCLUB net, actor and critics (SPEC section 1).

Every module works on any leading batch shape: inputs are [..., features].

`dtype` is the compute dtype (config field `compute_dtype`): the dtype of the activations and of the matmul
inputs. Parameters are float32 whatever it is (flax's `param_dtype`), so the optimiser's states and updates stay
float32, and every module returns float32, so the losses are computed in float32. Below float32 each module's
output layer (HeadDense) accumulates and returns its product in float32, with the float32 bias, so an output (a
Q value, a policy mean, an embedding's mean and variance, a prediction) is not rounded to the compute dtype.
`compute_dtype_scope` (Networks) picks the networks built at the compute dtype: all, the SAC networks (rl: the
policy, Q and V) or the critics (Q and V); the others are built at float32.

`pad_to` (config field `pad_hidden_to`; 0 = off) rounds every hidden width of the MLPs, the policy and the
critics up to a multiple of it, e.g. 300 -> 304 (bfloat16 rows of 16-byte multiples) or 320. The extra units are
inert: their kernel columns in and rows out and their biases start at zero, so their activations are
relu(0) = 0, every gradient reaching those weights is 0 (a zero input row, or a zero upstream weight), and Adam
leaves a parameter whose gradient has always been zero at zero. The real block of each kernel is drawn with the
unpadded shape from the same key, so a padded network starts from the unpadded one's values and computes the same
function; only the matmuls' shapes (and their reduction order) change. The GRU encoder is never padded.

`gemm` (config field `gemm_reductions`; False = off) builds every dense layer as `GemmDense` instead of flax's
`nn.Dense`: the same parameters (names, shapes, float32 values from the same key) and the same function, with a
custom backward pass that computes the gradients' sums over the batch rows as GEMMs. On the GPU, XLA lowers the
bias gradient (dy summed over the rows) and the kernel gradient of a 1-wide output layer (a [K, R] x [R, 1] dot
that it strength-reduces) to column reductions over the batch axis, which run far below memory speed (an H200
profile: about 5x their memory time at [seeds, 4096, 320]); here they are dots XLA keeps as GEMMs: ones [8, R] x
dy [R, N] for the bias, and thin outputs zero-padded to 8 columns. Numerically they are the same sums; only the
summation order changes. The MLPs, the policy, the critics, the vCLUB net and the GRU encoder's trunk and head
use it; the GRU cell stays flax's.
"""

from __future__ import annotations

import itertools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.linen.dtypes import promote_dtype
from flax.linen.linear import default_kernel_init

from globex_jax import kernels
from globex_jax.kernels import column_sums

xavier_normal = nn.initializers.xavier_normal()
xavier_uniform = nn.initializers.xavier_uniform()
zeros = nn.initializers.zeros

VAR_FLOOR = 1e-7
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


# ---- GemmDense: nn.Dense with its batch-axis reductions as GEMMs -----------------------------------------

# Output widths below this are zero-padded to it in the matmuls, so XLA keeps them GEMMs.
GEMM_MIN_WIDTH = 8


def _pad_cols(a, width: int):
    """a [..., N] zero-padded to [..., width] (N <= width)."""
    return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])


def _thin(a):
    """a [..., N] padded to GEMM_MIN_WIDTH columns when N is below it, else a."""
    return _pad_cols(a, GEMM_MIN_WIDTH) if a.shape[-1] < GEMM_MIN_WIDTH else a


_dot = kernels.dot


def _accumulate_in(dtype, target):
    """The preferred element type of a product of `dtype` operands returned in `target`: None (the operands'
    own) where they are the same."""
    return None if target == dtype else target


def _gemm_dense_fwd(x, kernel, bias):
    n = kernel.shape[1]
    y = _dot(x, _thin(kernel.astype(x.dtype)), (x.ndim - 1, 0), _accumulate_in(x.dtype, bias.dtype))[..., :n]
    return y + bias, (x, kernel)


def _gemm_dense_bwd(res, dy):
    x, kernel = res
    k, n = kernel.shape
    dt = x.dtype
    x2, dy2 = x.reshape(-1, k), _thin(dy.reshape(-1, n))  # [R, K], [R, max(N, 8)] (dy in the output's dtype)
    dx = _dot(dy.astype(dt), kernel.astype(dt), (dy.ndim - 1, 1))  # [..., K]
    dkernel = _dot(x2, dy2.astype(dt), (0, 0), _accumulate_in(dt, kernel.dtype))[:, :n]  # [K, N]
    dbias = column_sums(dy2)[:n]  # ones [8, R] @ dy2, the ones behind a barrier so XLA keeps it a GEMM
    return dx, dkernel, dbias


@jax.custom_vjp
def gemm_dense(x, kernel, bias):
    """x [..., K] @ kernel [K, N] + bias [N], the product in x's dtype (the kernel cast to it), accumulated and
    returned in the bias's dtype: one dtype throughout for GemmDense, a float32 kernel and bias for a bfloat16
    HeadDense; the backward pass's sums over the rows of x (the kernel and bias gradients) are GEMMs, the
    kernel's and the bias's accumulated in their own dtypes."""
    return _gemm_dense_fwd(x, kernel, bias)[0]


gemm_dense.defvjp(_gemm_dense_fwd, _gemm_dense_bwd)


class GemmDense(nn.Module):
    """A drop-in for `nn.Dense(features, kernel_init=..., bias_init=..., dtype=...)` whose product is
    `gemm_dense`: the same parameters ("kernel" [in, out], "bias" [out], param_dtype, drawn by the same
    initialiser calls in the same order), inputs and parameters promoted to `dtype` as nn.Dense does, the result in
    that dtype."""

    features: int
    dtype: Any = None
    param_dtype: Any = jnp.float32
    kernel_init: nn.initializers.Initializer = default_kernel_init
    bias_init: nn.initializers.Initializer = zeros

    def declare(self, inputs):
        """The layer's (kernel, bias), declared as nn.Dense declares them (from a compact method)."""
        shape = (jnp.shape(inputs)[-1], self.features)
        kernel = self.param("kernel", self.kernel_init, shape, self.param_dtype)
        return kernel, self.param("bias", self.bias_init, (self.features,), self.param_dtype)

    @nn.compact
    def __call__(self, inputs):
        inputs, kernel, bias = promote_dtype(inputs, *self.declare(inputs), dtype=self.dtype)
        return gemm_dense(inputs, kernel, bias)


# ---- output layers below float32: the product accumulated and returned in float32 ---------------------------

class HeadDense(GemmDense):
    """An output layer at a compute dtype below float32 (bfloat16): GemmDense's (nn.Dense's) float32 parameters,
    the inputs and the kernel multiplied in `dtype`, the product accumulated in float32 and the float32 bias added
    to it: [..., in] -> [..., out] float32, unrounded.

    Rounding an output to bfloat16 would quantise it to 8 significant bits: a critic's Q of about 300 to steps of
    2, coarser than the TD errors it is fitted to. The fused critics' kernels (kernels.fused_mlp) return their
    output so too. gemm: the backward pass's row sums as GEMMs (gemm_dense), as GemmDense's, the kernel's and
    the bias's accumulated in float32."""

    gemm: bool = False

    @nn.compact
    def __call__(self, inputs):
        kernel, bias = self.declare(inputs)
        x = jnp.asarray(inputs, self.dtype)
        if self.gemm:
            return gemm_dense(x, kernel, bias)
        return _dot(x, kernel.astype(self.dtype), (x.ndim - 1, 0), jnp.float32) + bias


def layer_cls(dtype, gemm: bool, head: bool = False):
    """The class of a dense layer: GemmDense (gemm) or nn.Dense; an output layer (head) at a compute dtype below
    float32 is a HeadDense, whose output is not rounded to that dtype. At float32 a head is the plain layer."""
    if head and jnp.dtype(dtype) != jnp.float32:
        return lambda *a, **k: HeadDense(*a, gemm=gemm, **k)
    return GemmDense if gemm else nn.Dense


def dense(features: int, kernel_init, dtype, gemm: bool, index: int, head: bool = False):
    """The index-th dense layer of a module (an output layer: head), named as flax names the index-th nn.Dense
    (Dense_<index>), so every class gives the same parameter tree."""
    return layer_cls(dtype, gemm, head)(features, kernel_init=kernel_init, bias_init=zeros, dtype=dtype,
                                        name=f"Dense_{index}")


# ---- the modules -------------------------------------------------------------------------------------------

def padded(width: int, pad_to: int) -> int:
    """width rounded up to a multiple of pad_to (0: unchanged)."""
    return -(-width // pad_to) * pad_to if pad_to else width


def padded_init(base, fan_in: int, fan_out: int):
    """A kernel initialiser that draws base's [fan_in, fan_out] kernel and zero-pads it to the asked shape."""

    def init(key, shape, dtype=jnp.float32):
        real = base(key, (fan_in, fan_out), dtype)
        return jnp.pad(real, ((0, shape[0] - fan_in), (0, shape[1] - fan_out)))

    return init


def dense_stack(x, hidden, kernel_init, dtype, pad_to, gemm=False):
    """The ReLU hidden layers of an MLP (Dense_0 ... Dense_<len(hidden) - 1>), each width padded to pad_to;
    returns (activations, real width)."""
    fan_in = x.shape[-1]
    for i, width in enumerate(hidden):
        init = padded_init(kernel_init, fan_in, width) if pad_to else kernel_init
        x = nn.relu(dense(padded(width, pad_to), init, dtype, gemm, i)(x))
        fan_in = width
    return x, fan_in


def dense_out(x, width, fan_in, kernel_init, dtype, pad_to, gemm, index):
    """An output layer of `width` units (Dense_<index>) on (possibly padded) inputs of real width fan_in."""
    init = padded_init(kernel_init, fan_in, width) if pad_to else kernel_init
    return dense(width, init, dtype, gemm, index, head=True)(x).astype(jnp.float32)


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    kernel_init: nn.initializers.Initializer = xavier_normal
    dtype: Any = jnp.float32
    pad_to: int = 0
    gemm: bool = False

    @nn.compact
    def __call__(self, x):
        x, fan_in = dense_stack(x, self.hidden, self.kernel_init, self.dtype, self.pad_to, self.gemm)
        n = len(self.hidden)
        return dense_out(x, self.out, fan_in, self.kernel_init, self.dtype, self.pad_to, self.gemm, n)


class GaussianEncoder(nn.Module):
    """One transition c [..., C] -> (mu, var) [..., L]; var = softplus(raw) floored at 1e-7."""

    hidden: Sequence[int]
    latent_dim: int
    dtype: Any = jnp.float32
    pad_to: int = 0
    gemm: bool = False

    @nn.compact
    def __call__(self, c):
        h = MLP(self.hidden, 2 * self.latent_dim, dtype=self.dtype, pad_to=self.pad_to, gemm=self.gemm)(c)
        mu, raw = jnp.split(h, 2, axis=-1)
        return mu, jnp.maximum(jax.nn.softplus(raw), VAR_FLOOR)


class GRUEncoder(nn.Module):
    """The recurrent local encoder (`local_encoder=gru`, Fig. 8): q_l(. | c_{0:t}) from a GRU over the
    episode.

    As PEARL's recurrent encoder (oyster's RecurrentEncoder, with a GRU for its LSTM): each transition
    c [..., C] goes through an MLP trunk (`hidden`, ReLU on every layer), then a GRU cell of width hidden[-1],
    then a linear head to (mu, var) [..., L], var = softplus(raw) floored at 1e-7 as in GaussianEncoder. The
    trunk and head are Xavier-normal with zero biases as the MLP encoders; the cell keeps flax's GRUCell
    initialisation (Xavier-normal input kernels here, orthogonal recurrent kernels, zero biases). The state h
    is float32.

    Methods (`apply(..., method=...)`): `embed(c)`, the trunk; `cell(h, x)`, one GRU step; `head(h)`,
    (mu, var). `__call__(h, c)` is one whole step, head(cell(h, embed(c))), and is what `init` traces.
    """

    hidden: Sequence[int]
    latent_dim: int
    dtype: Any = jnp.float32
    gemm: bool = False  # GemmDense for the trunk and head (the cell stays flax's)

    def setup(self):
        def layer(w, head=False):  # named by the attribute it is set to (trunk_<i>, out)
            return layer_cls(self.dtype, self.gemm, head)(w, kernel_init=xavier_normal, bias_init=zeros,
                                                          dtype=self.dtype)

        self.trunk = [layer(w) for w in self.hidden]
        self.gru = nn.GRUCell(self.hidden[-1], kernel_init=xavier_normal, dtype=self.dtype)
        self.out = layer(2 * self.latent_dim, head=True)

    def embed(self, c):
        for layer in self.trunk:
            c = nn.relu(layer(c))
        return c

    def cell(self, h, x):
        return self.gru(h, x)[0].astype(jnp.float32)

    def head(self, h):
        mu, raw = jnp.split(self.out(h).astype(jnp.float32), 2, axis=-1)
        return mu, jnp.maximum(jax.nn.softplus(raw), VAR_FLOOR)

    def __call__(self, h, c):
        return self.head(self.cell(h, self.embed(c)))


class ClubNet(nn.Module):
    """vCLUB's Gaussian g(y | x): x [..., L] -> (mu, logvar) [..., L]; logvar is tanh-bounded."""

    hidden: int
    latent_dim: int
    dtype: Any = jnp.float32
    gemm: bool = False

    @nn.compact
    def __call__(self, x):
        index = itertools.count()  # Dense_<i> in the order the layers are built, as flax's own naming

        def layer(w, head=False):
            return dense(w, default_kernel_init, self.dtype, self.gemm, next(index), head)

        mu = layer(self.latent_dim, head=True)(nn.relu(layer(self.hidden)(x))).astype(jnp.float32)
        logvar = jnp.tanh(layer(self.latent_dim, head=True)(nn.relu(layer(self.hidden)(x))).astype(jnp.float32))
        return mu, logvar


class Policy(nn.Module):
    """[s, z] -> (mean, log_std) of the pre-tanh Gaussian; log_std clipped to [-20, 2]."""

    hidden: Sequence[int]
    action_size: int
    dtype: Any = jnp.float32
    pad_to: int = 0
    gemm: bool = False

    @nn.compact
    def __call__(self, x):
        x, fan_in = dense_stack(x, self.hidden, xavier_uniform, self.dtype, self.pad_to, self.gemm)
        n = len(self.hidden)
        out = (x, self.action_size, fan_in, xavier_uniform, self.dtype, self.pad_to, self.gemm)
        mean, log_std = dense_out(*out, n), dense_out(*out, n + 1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class DenseParams(nn.Module):
    """A dense layer's parameters alone, as nn.Dense declares them ("kernel" [in, out], then "bias" [out],
    float32, the same initialiser calls in the same order), for a module that computes with them itself."""

    features: int
    kernel_init: nn.initializers.Initializer = default_kernel_init

    @nn.compact
    def __call__(self, fan_in: int):
        kernel = self.param("kernel", self.kernel_init, (fan_in, self.features), jnp.float32)
        bias = self.param("bias", zeros, (self.features,), jnp.float32)
        return kernel, bias


class FusedMLP(nn.Module):
    """MLP(hidden, 1)'s parameters (Dense_0 ... Dense_<n>, padded as MLP pads them) and function, computed by
    `kernels.fused_mlp` (config field `fused_critics`): [..., D] -> [..., 1] float32."""

    hidden: Sequence[int]
    dtype: Any = jnp.float32
    pad_to: int = 0

    @nn.compact
    def __call__(self, x):
        fan_in, width_in = x.shape[-1], x.shape[-1]
        params = []
        for i, width in enumerate(list(self.hidden) + [1]):
            out = padded(width, self.pad_to) if i < len(self.hidden) else 1
            init = padded_init(xavier_normal, fan_in, width) if self.pad_to else xavier_normal
            params.append(DenseParams(out, kernel_init=init, name=f"Dense_{i}")(width_in))
            fan_in, width_in = width, out
        ks, bs = zip(*params)
        return kernels.fused_mlp(x.astype(self.dtype), ks, bs)[..., None]


class Scalar(nn.Module):
    """Q(s, a, z) or V(s, z): inputs concatenated upstream, [..., D] -> [...].

    fused (config field `fused_critics`): the same parameters and function through FusedMLP's Pallas kernels."""

    hidden: Sequence[int]
    dtype: Any = jnp.float32
    pad_to: int = 0
    gemm: bool = False
    fused: bool = False

    @nn.compact
    def __call__(self, x):
        if self.fused:
            return FusedMLP(self.hidden, dtype=self.dtype, pad_to=self.pad_to, name="MLP_0")(x)[..., 0]
        return MLP(self.hidden, 1, dtype=self.dtype, pad_to=self.pad_to, gemm=self.gemm)(x)[..., 0]


class Networks:
    """The modules of one run, built from static sizes."""

    def __init__(self, cfg, obs_size: int, action_size: int, context_size: int):
        L = cfg.latent_dim
        # compute_dtype for the networks of compute_dtype_scope, float32 for the others
        low, scope = jnp.dtype(cfg.compute_dtype), cfg.compute_dtype_scope
        dt = low if scope == "all" else jnp.dtype(jnp.float32)  # the encoders, the decoder, the vCLUB net
        dt_pi = low if scope in ("all", "rl") else jnp.dtype(jnp.float32)
        pad, gemm = cfg.pad_hidden_to, cfg.gemm_reductions
        self.globex = cfg.algo == "globex"
        # The recurrent local encoder, and the width of its state (0: none, the MLP encoder or PEARL).
        self.gru = self.globex and cfg.local_encoder == "gru"
        self.hidden_size = cfg.encoder_hidden[-1] if self.gru else 0
        self.enc_g = GaussianEncoder(cfg.encoder_hidden, L, dtype=dt, pad_to=pad, gemm=gemm)
        self.enc_l = GRUEncoder(cfg.encoder_hidden, L, dtype=dt, gemm=gemm) if self.gru else GaussianEncoder(
            cfg.encoder_hidden, L, dtype=dt, pad_to=pad, gemm=gemm)
        self.dec = MLP(cfg.decoder_hidden, context_size, dtype=dt, pad_to=pad, gemm=gemm)
        self.club = ClubNet(cfg.club_hidden, L, dtype=dt, gemm=gemm)
        self.policy = Policy(cfg.rl_hidden, action_size, dtype=dt_pi, pad_to=pad, gemm=gemm)
        fused = cfg.fused_critics
        self.q = Scalar(cfg.rl_hidden, dtype=low, pad_to=pad, gemm=gemm, fused=fused)
        self.v = Scalar(cfg.rl_hidden, dtype=low, pad_to=pad, gemm=gemm, fused=fused)
        self.obs_size, self.action_size, self.context_size = obs_size, action_size, context_size
        zg = L if cfg.sample_global_embedding else 2 * L
        zl = (L if cfg.sample_local_embedding else 2 * L) if self.globex else 0
        self.z_size = zg + zl

    def init(self, key):
        """All parameters. Q1 and Q2 get independent initialisations [dev]."""
        ks = jax.random.split(key, 8)
        c = jnp.zeros((1, self.context_size))
        L = self.enc_g.latent_dim
        s = jnp.zeros((1, self.obs_size))
        a = jnp.zeros((1, self.action_size))
        z = jnp.zeros((1, self.z_size))
        params = {
            "enc_g": self.enc_g.init(ks[0], c),
            "policy": self.policy.init(ks[4], jnp.concatenate([s, z], -1)),
            "q1": self.q.init(ks[5], jnp.concatenate([s, a, z], -1)),
            "q2": self.q.init(ks[6], jnp.concatenate([s, a, z], -1)),
            "v": self.v.init(ks[7], jnp.concatenate([s, z], -1)),
        }
        if self.globex:
            params["enc_l"] = (self.enc_l.init(ks[1], jnp.zeros((1, self.hidden_size)), c) if self.gru
                               else self.enc_l.init(ks[1], c))
            params["dec"] = self.dec.init(ks[2], jnp.zeros((1, 2 * L)))
            params["club"] = self.club.init(ks[3], jnp.zeros((1, L)))
        return params


# ---- the GRU local encoder over time (params: params["enc_l"] of a GRUEncoder) -----------------------------

def gru_initial(enc: GRUEncoder, params, context_size: int):
    """h_{-1} [W], the state at an episode start: one step from the zero state on the zero context c_{-1} = 0.

    So its head is q_l(. | 0), what `local_init=encoder_zero` and the t = 0 prior are with the MLP encoder.
    """
    x = enc.apply(params, jnp.zeros((context_size,)), method=GRUEncoder.embed)
    return enc.apply(params, jnp.zeros((enc.hidden[-1],)), x, method=GRUEncoder.cell)


def gru_step(enc: GRUEncoder, params, h, c):
    """h_t = GRU(h_{t-1}, c_t): h [..., W], c [..., C] -> [..., W]."""
    return enc.apply(params, h, enc.apply(params, c, method=GRUEncoder.embed), method=GRUEncoder.cell)


def gru_head(enc: GRUEncoder, params, h):
    """q_l's (mu, var) [..., L] from the state h [..., W]."""
    return enc.apply(params, h, method=GRUEncoder.head)


def gru_segments(enc: GRUEncoder, params, c, first, h_before, context_size: int):
    """q_l along segments of consecutive steps, and the previous step's q_l (the prior of KL_l).

    c: [..., S, C], the segment's contexts in time order; first: [..., S], 1 where a row starts an episode
    (the state restarts from h_{-1} there); h_before: [..., W], the state before the segment's first row (used
    only where that row does not start an episode). Returns (mu, var, mu_prev, var_prev), each [..., S, L]:
    q_l after each row, and q_l of the state that row updates (q_l at t - 1; q_l(. | 0) at an episode start).
    The trunk runs on every row at once; only the cell is a lax.scan over S.
    """
    x = jnp.moveaxis(enc.apply(params, c, method=GRUEncoder.embed), -2, 0)  # [S, ..., W]
    h_init = gru_initial(enc, params, context_size)

    def step(h, xs):
        x_t, first_t = xs
        h_in = jnp.where(first_t[..., None] > 0, h_init, h)
        h_out = enc.apply(params, h_in, x_t, method=GRUEncoder.cell)
        return h_out, (h_in, h_out)

    _, (h_in, h_out) = jax.lax.scan(step, h_before, (x, jnp.moveaxis(first, -1, 0)))
    mu, var = gru_head(enc, params, jnp.moveaxis(h_out, 0, -2))
    mu_p, var_p = gru_head(enc, params, jnp.moveaxis(h_in, 0, -2))
    return mu, var, mu_p, var_p
