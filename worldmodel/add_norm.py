"""A residual add followed by a LayerNorm, in XLA or as one fused GPU kernel.

In a pre-LN transformer each sub-layer's output y is added to the residual stream x and the sum is normalised
for the next sub-layer. XLA runs that as three kernels (the add with the statistics' reductions, the rsqrt, the
normalisation), each reading the (N, d) operands again; with the planner's 5000 candidates of d = 600 they cost
about a fifth of a TSSM CEM step on an H100 (docs/benchmarks.md, planners). On a CUDA GPU one Pallas (Triton)
kernel reads x and y once and writes the sum and its normalisation once. Both forms compute the same function
(float32 statistics, E[s²] - E[s]² as flax's LayerNorm); the kernel is tested against XLA in Pallas' interpret
mode on the CPU. No gradient: it serves imagination, which nothing differentiates.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

# Rows per kernel program; a power of two, as Triton's blocks must be.
ROWS = 8
# Tests set this to run the kernel in Pallas' interpret mode on any platform.
INTERPRET = False


def _kernel(*refs, has_y: bool, n: int, d: int, eps: float):
    if has_y:
        x_ref, y_ref, g_ref, b_ref, s_ref, o_ref = refs
    else:
        x_ref, g_ref, b_ref, o_ref = refs
    cols = jnp.arange(x_ref.shape[1]) < d  # the block runs past the d features
    mask = (pl.program_id(0) * ROWS + jnp.arange(ROWS) < n)[:, None] & cols[None, :]
    load = functools.partial(pltriton.load, mask=mask, other=0)
    s = load(x_ref)
    if has_y:  # rounded to the stream's dtype before the statistics, as XLA's add then LayerNorm
        s = (s.astype(jnp.float32) + load(y_ref).astype(jnp.float32)).astype(s_ref.dtype)
        pltriton.store(s_ref, s, mask=mask)
    s = s.astype(jnp.float32)
    mean = jnp.sum(s, axis=1) / d
    var = jnp.maximum(jnp.sum(s * s, axis=1) / d - mean * mean, 0.0)
    g = pltriton.load(g_ref, mask=cols, other=0).astype(jnp.float32)
    b = pltriton.load(b_ref, mask=cols, other=0).astype(jnp.float32)
    out = (s - mean[:, None]) * (jax.lax.rsqrt(var + eps)[:, None] * g[None, :]) + b[None, :]
    pltriton.store(o_ref, out.astype(o_ref.dtype), mask=mask)


def fused(x, y, scale, bias, eps: float, out_dtype, interpret: bool = False):
    """(x + y, LayerNorm(x + y)) for x, y (N, d), or LayerNorm(x) when y is None, as one Pallas kernel (Triton on
    a CUDA GPU; ``interpret`` runs it anywhere, for tests)."""
    N, d = x.shape
    width = 1 << (d - 1).bit_length()
    rows = pl.BlockSpec((ROWS, width), lambda i: (i, 0))
    vec = pl.BlockSpec((width,), lambda i: (0,))
    operands = (x,) if y is None else (x, y)
    out = jax.ShapeDtypeStruct((N, d), out_dtype)
    return pl.pallas_call(
        functools.partial(_kernel, has_y=y is not None, n=N, d=d, eps=eps),
        out_shape=out if y is None else (jax.ShapeDtypeStruct((N, d), x.dtype), out),
        grid=(pl.cdiv(N, ROWS),),
        in_specs=[rows] * len(operands) + [vec, vec],
        out_specs=rows if y is None else (rows, rows),
        compiler_params=pltriton.CompilerParams(num_warps=4, num_stages=1),
        interpret=interpret,
        name="add_norm",
    )(*operands, scale, bias)


def add_norm(ln: nnx.LayerNorm, x, y=None):
    """(s, ln(s)) with s = x + y (x when y is None), x and y (..., d): the fused kernel on CUDA GPUs, XLA elsewhere
    (chosen when the program is lowered)."""
    lead, d = x.shape[:-1], x.shape[-1]
    out_dtype = jnp.result_type(x) if ln.dtype is None else ln.dtype

    def plain(x, *y):
        s = x + y[0] if y else x
        return s, ln(s)

    def kernel(x, *y):
        out = fused(x.reshape(-1, d), y[0].reshape(-1, d) if y else None, ln.scale[...], ln.bias[...], ln.epsilon,
                    out_dtype, interpret=INTERPRET)
        s, out = out if y else (x, out)
        return s.reshape(lead + (d,)), out.reshape(lead + (d,))

    args = (x,) if y is None else (x, y)
    if INTERPRET:
        return kernel(*args)
    return jax.lax.platform_dependent(*args, cuda=kernel, default=plain)
