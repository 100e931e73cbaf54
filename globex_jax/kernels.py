"""Hand-written pieces of the train step: GEMM column sums, and the critics' MLP as fused Pallas kernels.

`column_sums(a)`: the sums over the rows of a [R, N] as a GEMM, ones [8, R] x a (behind an optimisation barrier,
so XLA cannot turn the product back into a reduce). XLA's GPU column reductions over a long batch axis run far
below memory speed; GEMMs do not (`gemm_reductions`, globex_jax/networks.py).

`fused_mlp(x, kernels, biases)` (config field `fused_critics`): the function of the critics' MLPs, relu hidden
layers and a 1-wide linear output, as Pallas kernels (the Triton backend on a GPU). The forward kernel keeps one
block of BLOCK_ROWS rows on chip through every layer: it reads x and the weights and writes the output (and, when
differentiated, each hidden layer's activations, which the backward pass needs). The backward kernel runs the
data pass for a block of rows through every layer at once: from dy and the saved activations it writes each
layer's pre-activation gradient and dx; the weight gradients are then GEMMs of XLA's (activations^T x gradients,
and the bias sums by `column_sums`). Against XLA's layer-by-layer program this drops the separate bias-add,
ReLU, ReLU-mask and reduction kernels and their round trips to HBM.

Layout: the hidden widths must be multiples of TILE (64; `pad_hidden_to=64` makes 300 -> 320), handled as
[BLOCK_ROWS, TILE] tiles (Triton's blocks are powers of two); the input width is zero-padded to a power of two
(at least 16) and the rows to a multiple of BLOCK_ROWS. The matmuls take the compute dtype's inputs with float32
accumulation; the bias add and ReLU are float32, rounded to the compute dtype once per layer. Parameters arrive
float32 and are cast here; the gradients come back float32.

Off a GPU the kernels run in Pallas's interpreter (`interpret=True`): the same arithmetic, for tests, and slow.
"""

from __future__ import annotations

import os
from functools import partial

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton


def _env_power_of_two(name: str, default: int, low: int, high: int) -> int:
    """An integer from the environment variable `name` (default when unset): a power of two in [low, high]."""
    raw = os.environ.get(name, "")
    if not raw:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value < low or value > high or value & (value - 1):
        raise ValueError(f"{name}={raw!r}: expected a power of two in [{low}, {high}]")
    return value


TILE = 64
# A program's rows. Every program reads all of the weights (from L2 at these sizes: three 320-wide layers'
# bfloat16 kernels are 600 KB, against an SM's 228 KB of shared memory), so more rows a program means fewer weight
# reads and more registers. GLOBEX_FUSED_BLOCK_ROWS and GLOBEX_FUSED_WARPS (Triton's warps a program) override the defaults, for
# tuning on a GPU with experiments.speed; neither changes a row's arithmetic.
BLOCK_ROWS = _env_power_of_two("GLOBEX_FUSED_BLOCK_ROWS", 64, 16, 256)
# 4 warps share a block's tiles; no software pipelining (the kernels have no loops: every tile product is
# unrolled). On an H100 (the critic's MLP, 5 seeds x 4096 rows, 320 wide, bf16; BENCHMARKS.md section 2.11) 64 rows
# x 4 warps took 323.8 us forward + backward, 64 x 8 386.2 us, 128 x 8 324.9 us, 128 x 16 472.2 us.
NUM_WARPS = _env_power_of_two("GLOBEX_FUSED_WARPS", 4, 1, 32)
_SUM_ROWS = 8  # the ones operand's rows in column_sums (a GEMM's smallest useful M)


def dot(a, b, contract, out_dtype=None, precision=None):
    """lax.dot_general contracting a's axis contract[0] with b's contract[1] (at the default precision unless
    `precision` says)."""
    return jax.lax.dot_general(a, b, (((contract[0],), (contract[1],)), ((), ())), precision=precision,
                               preferred_element_type=out_dtype)


def _tile_dot(a, b, contract):
    """A tile product inside a kernel, float32 accumulation. Float32 tiles are multiplied in full precision
    (Triton's default for them is TF32); bfloat16 tiles as they are."""
    precision = jax.lax.Precision.HIGHEST if a.dtype == jnp.float32 else None
    return dot(a, b, contract, jnp.float32, precision)


def column_sums(a, out_dtype=None):
    """The sums over the rows of a [R, N] -> [N], as the GEMM ones [8, R] x a."""
    ones = jax.lax.optimization_barrier(jnp.ones((_SUM_ROWS, a.shape[0]), a.dtype))
    return dot(ones, a, (1, 0), out_dtype)[0]


# ---- the fused MLP -----------------------------------------------------------------------------------------

def check_widths(hidden) -> None:
    """Raise ValueError unless every hidden width is a positive multiple of TILE."""
    bad = [w for w in hidden if w <= 0 or w % TILE]
    if bad:
        raise ValueError(f"fused_mlp: hidden widths must be multiples of {TILE}, got {list(hidden)}")


def _input_width(d: int) -> int:
    """The input width d zero-padded to a power of two, at least 16 (a Triton dot's smallest K)."""
    return max(16, 1 << (d - 1).bit_length())


# None: the interpreter off a GPU, compiled kernels on one; True / False force either (a test lowers the compiled
# kernels for the GPU on a CPU machine, `jax.jit(f).trace(...).lower(lowering_platforms=("cuda",))`).
INTERPRET: bool | None = None


def _interpret() -> bool:
    return jax.default_backend() != "gpu" if INTERPRET is None else INTERPRET


def _triton(num_warps: int):
    """The Triton backend's launch parameters (naming them picks Pallas's Triton backend on a GPU)."""
    return pltriton.CompilerParams(num_warps=num_warps, num_stages=1)


def _full(shape):
    """A BlockSpec of the whole array, the same block at every grid step."""
    return pl.BlockSpec(shape, lambda i: (0,) * len(shape))


def _rows(br: int, width):
    """A BlockSpec of br rows (and every column, if 2-D) at grid step i."""
    if width is None:
        return pl.BlockSpec((br,), lambda i: (i,))
    return pl.BlockSpec((br, width), lambda i: (i, 0))


def _forward_kernel(n: int, widths, dp: int, save: bool, br: int):
    """The forward kernel of an MLP with n hidden layers of `widths` on dp-wide inputs.

    Refs: x [BR, dp], W_0 .. W_{n-1}, w_out [H_{n-1}], b_0 .. b_{n-1}; outputs y [BR] (float32, without the
    output bias), then (save) h_0 .. h_{n-1} [BR, H_k] in the compute dtype.
    """

    def kernel(x_ref, *refs):
        w_refs, w_out_ref, b_refs = refs[:n], refs[n], refs[n + 1:2 * n + 1]
        y_ref, h_refs = refs[2 * n + 1], refs[2 * n + 2:]
        dtype = x_ref.dtype
        tiles, tile_widths = [x_ref[...]], [dp]
        for k in range(n):
            out = []
            for j in range(widths[k] // TILE):
                cols = pl.ds(j * TILE, TILE)
                acc = jnp.zeros((br, TILE), jnp.float32)
                start = 0
                for t, w in zip(tiles, tile_widths):
                    acc += _tile_dot(t, w_refs[k][pl.ds(start, w), cols], (1, 0))
                    start += w
                acc += b_refs[k][cols].astype(jnp.float32)[None, :]
                h = jnp.maximum(acc, 0.0).astype(dtype)
                if save:
                    h_refs[k][:, cols] = h
                out.append(h)
            tiles, tile_widths = out, [TILE] * len(out)
        y = jnp.zeros((br,), jnp.float32)
        for j, t in enumerate(tiles):
            w = w_out_ref[pl.ds(j * TILE, TILE)].astype(jnp.float32)
            y += jnp.sum(t.astype(jnp.float32) * w[None, :], axis=1)
        y_ref[...] = y

    return kernel


def _backward_kernel(n: int, widths, dp: int, br: int):
    """The backward data pass of the same MLP for one block of rows.

    Refs: dy [BR] float32, h_0 .. h_{n-1}, W_0 .. W_{n-1}, w_out; outputs dx [BR, dp], then g_0 .. g_{n-1}
    [BR, H_k], the gradients of the loss with respect to each hidden layer's pre-activation (compute dtype).
    """

    def kernel(dy_ref, *refs):
        h_refs, w_refs, w_out_ref = refs[:n], refs[n:2 * n], refs[2 * n]
        dx_ref, g_refs = refs[2 * n + 1], refs[2 * n + 2:]
        dtype = h_refs[0].dtype
        dy = dy_ref[...]
        g = []
        for j in range(widths[n - 1] // TILE):
            cols = pl.ds(j * TILE, TILE)
            w = w_out_ref[cols].astype(jnp.float32)
            gj = jnp.where(h_refs[n - 1][:, cols] > 0, dy[:, None] * w[None, :], 0.0).astype(dtype)
            g_refs[n - 1][:, cols] = gj
            g.append(gj)
        for k in range(n - 1, 0, -1):  # W_k [H_{k-1}, H_k]: from g_k to g_{k-1}
            prev = []
            for i in range(widths[k - 1] // TILE):
                rows = pl.ds(i * TILE, TILE)
                acc = jnp.zeros((br, TILE), jnp.float32)
                for j, gj in enumerate(g):
                    acc += _tile_dot(gj, w_refs[k][rows, pl.ds(j * TILE, TILE)], (1, 1))
                gi = jnp.where(h_refs[k - 1][:, rows] > 0, acc, 0.0).astype(dtype)
                g_refs[k - 1][:, rows] = gi
                prev.append(gi)
            g = prev
        acc = jnp.zeros((br, dp), jnp.float32)
        for j, gj in enumerate(g):
            acc += _tile_dot(gj, w_refs[0][:, pl.ds(j * TILE, TILE)], (1, 1))
        dx_ref[...] = acc.astype(dx_ref.dtype)

    return kernel


def _prepare(x, kernels, biases, br: int):
    """x [R, D] and the float32 parameters -> (x padded [Rp, dp], hidden kernels (W_0 padded to dp rows), w_out
    [H], hidden biases), all in x's dtype."""
    dtype = x.dtype
    r, d = x.shape
    dp = _input_width(d)
    rp = -(-r // br) * br
    xp = jnp.pad(x, ((0, rp - r), (0, dp - d)))
    ws = [k.astype(dtype) for k in kernels[:-1]]
    ws[0] = jnp.pad(ws[0], ((0, dp - d), (0, 0)))
    w_out = kernels[-1][:, 0].astype(dtype)
    bs = [b.astype(dtype) for b in biases[:-1]]
    return xp, ws, w_out, bs


def _forward(x, kernels, biases, save: bool, br: int, warps: int):
    """(y [R] float32, the padded operands and saved activations for the backward pass)."""
    xp, ws, w_out, bs = _prepare(x, kernels, biases, br)
    rp, dp = xp.shape
    n = len(ws)
    widths = tuple(w.shape[1] for w in ws)
    out_shape = [jax.ShapeDtypeStruct((rp,), jnp.float32)]
    out_specs = [_rows(br, None)]
    if save:
        out_shape += [jax.ShapeDtypeStruct((rp, w), x.dtype) for w in widths]
        out_specs += [_rows(br, w) for w in widths]
    outs = pl.pallas_call(
        _forward_kernel(n, widths, dp, save, br),
        out_shape=out_shape,
        grid=(rp // br,),
        in_specs=[_rows(br, dp)] + [_full(w.shape) for w in ws] + [_full(w_out.shape)] + [_full(b.shape) for b in bs],
        out_specs=out_specs,
        interpret=_interpret(),
        compiler_params=_triton(warps),
        name="fused_mlp_forward",
    )(xp, *ws, w_out, *bs)
    y = outs[0][:x.shape[0]] + biases[-1][0].astype(jnp.float32)
    return y, (xp, ws, w_out, outs[1:])


def _backward(x_shape, xp, ws, w_out, hs, dy, br: int, warps: int):
    """The gradients (dx [R, D], kernels, biases) from the forward pass's operands and dy [R] float32."""
    rp, dp = xp.shape
    r, d = x_shape
    n = len(ws)
    widths = tuple(w.shape[1] for w in ws)
    dtype = xp.dtype
    dyp = jnp.pad(dy.astype(jnp.float32), (0, rp - r))  # padded rows: dy = 0, so every gradient there is 0
    outs = pl.pallas_call(
        _backward_kernel(n, widths, dp, br),
        out_shape=[jax.ShapeDtypeStruct((rp, dp), dtype)] + [jax.ShapeDtypeStruct((rp, w), dtype) for w in widths],
        grid=(rp // br,),
        in_specs=[_rows(br, None)] + [_rows(br, w) for w in widths] + [_full(w.shape) for w in ws]
        + [_full(w_out.shape)],
        out_specs=[_rows(br, dp)] + [_rows(br, w) for w in widths],
        interpret=_interpret(),
        compiler_params=_triton(warps),
        name="fused_mlp_backward",
    )(dyp, *hs, *ws, w_out)
    dx, gs = outs[0][:r, :d], outs[1:]
    f32 = jnp.float32
    inputs = [xp] + list(hs[:-1])
    dkernels = [dot(a, g, (0, 0), f32) for a, g in zip(inputs, gs)]
    dkernels[0] = dkernels[0][:d]
    dy_c = dyp.astype(dtype)[:, None]
    dkernels.append(dot(hs[-1], jnp.pad(dy_c, ((0, 0), (0, _SUM_ROWS - 1))), (0, 0), f32)[:, :1])
    dbiases = [column_sums(g, f32) for g in gs] + [column_sums(jnp.pad(dy_c, ((0, 0), (0, _SUM_ROWS - 1))), f32)[:1]]
    return dx, tuple(dkernels), tuple(dbiases)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _fused_mlp_2d(x, kernels, biases, br, warps):
    return _forward(x, kernels, biases, False, br, warps)[0]


def _fused_fwd(x, kernels, biases, br, warps):
    y, (xp, ws, w_out, hs) = _forward(x, kernels, biases, True, br, warps)
    return y, (x, xp, ws, w_out, tuple(hs))


def _fused_bwd(br, warps, res, dy):
    x, xp, ws, w_out, hs = res
    return _backward(x.shape, xp, ws, w_out, hs, dy, br, warps)


_fused_mlp_2d.defvjp(_fused_fwd, _fused_bwd)


def fused_mlp(x, kernels, biases, block_rows: int | None = None, num_warps: int | None = None):
    """relu MLP with a 1-wide linear output: x [..., D] (the compute dtype) -> [...] float32.

    kernels: W_0 [D, H_0], ..., W_{n-1} [H_{n-2}, H_{n-1}], W_out [H_{n-1}, 1]; biases: b_0 [H_0], ...,
    b_out [1]; float32 (flax's nn.Dense layout). Every H_k a multiple of TILE. block_rows and num_warps (powers
    of two; default BLOCK_ROWS and NUM_WARPS) set the kernels' launch, not their arithmetic."""
    check_widths([k.shape[1] for k in kernels[:-1]])
    if kernels[-1].shape[1] != 1:
        raise ValueError(f"fused_mlp: the output layer must be 1 wide, got {kernels[-1].shape}")
    br = BLOCK_ROWS if block_rows is None else block_rows
    warps = NUM_WARPS if num_warps is None else num_warps
    for name, v in (("block_rows", br), ("num_warps", warps)):
        if v < 1 or v & (v - 1):
            raise ValueError(f"fused_mlp: {name} must be a power of two, got {v}")
    if br < 16:
        raise ValueError(f"fused_mlp: block_rows must be at least 16 (a Triton dot's smallest M), got {br}")
    lead = x.shape[:-1]
    y = _fused_mlp_2d(x.reshape(-1, x.shape[-1]), tuple(kernels), tuple(biases), br, warps)
    return y.reshape(lead)
