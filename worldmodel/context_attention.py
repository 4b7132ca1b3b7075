"""Attention of imagined candidates over a shared observed context, in XLA or as one fused GPU kernel.

When the planner scores its candidates, every candidate's query attends to the same observed keys/values (the
context, computed once per control step) and to its own imagined ones. In XLA that is about eight kernels per
transformer layer (two batched matmuls against the context, the own-key scores, a concatenation, the softmax's
reductions, a split, the weighted sum) over the candidates' (N, heads, head_dim) arrays. On a CUDA GPU one Pallas
(Triton) kernel does it all per tile of candidates and head, reading q, k, v once and writing the result once
(docs/benchmarks.md, planners). Both forms compute the same function; the kernel is tested against the XLA form
in Pallas' interpret mode on the CPU.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

# Candidates per kernel program (one program per tile and head); a power of two, as Triton's blocks must be.
TILE = 64


def xla(q, keys, values, ck, cv, valid, scale: float):
    """q (N, H, D); keys, values: the candidates' own imagined steps so far, each (N, H, D); ck, cv (T, H, D) the
    shared context, valid (T,) which of its steps are visible. Returns (N, H, D) in q's dtype."""
    ein = functools.partial(jnp.einsum, preferred_element_type=jnp.float32)
    s_ctx = jnp.where(valid[None, None], ein("nhd,thd->nht", q, ck), -1e30)
    s_own = jnp.stack([ein("nhd,nhd->nh", q, k) for k in keys], -1)
    probs = jax.nn.softmax(jnp.concatenate([s_ctx, s_own], -1) * scale, -1).astype(q.dtype)
    p_ctx, p_own = probs[..., : ck.shape[0]], probs[..., ck.shape[0]:]
    out = ein("nht,thd->nhd", p_ctx, cv)
    for i, v in enumerate(values):
        out = out + p_own[..., i:i + 1] * v.astype(jnp.float32)
    return out.astype(q.dtype)


def _kernel(*refs, n_own: int, n: int, scale: float):
    q_ref, ck_ref, cv_ref, valid_ref = refs[:4]
    own_k, own_v, o_ref = refs[4:4 + n_own], refs[4 + n_own:4 + 2 * n_own], refs[-1]
    rows = pl.program_id(0) * TILE + jnp.arange(TILE)
    live = (rows < n)[:, None]  # the last tile runs past the candidates: masked loads and stores
    q = pltriton.load(q_ref, mask=live, other=0.0)
    s_ctx = pltriton.dot(q, ck_ref[...].T)  # (TILE, T) float32
    s_ctx = jnp.where(valid_ref[...][None, :] > 0, s_ctx, -1e30) * scale
    qf = q.astype(jnp.float32)
    s_own = [jnp.sum(qf * pltriton.load(k, mask=live, other=0.0).astype(jnp.float32), axis=1) * scale
             for k in own_k]
    m = jnp.max(s_ctx, axis=1)
    for s in s_own:
        m = jnp.maximum(m, s)
    e_ctx = jnp.exp(s_ctx - m[:, None])
    e_own = [jnp.exp(s - m) for s in s_own]
    total = jnp.sum(e_ctx, axis=1)
    for e in e_own:
        total = total + e
    p_ctx = (e_ctx / total[:, None]).astype(q.dtype)
    out = pltriton.dot(p_ctx, cv_ref[...])  # (TILE, D) float32
    for e, v in zip(e_own, own_v):
        p = (e / total).astype(q.dtype).astype(jnp.float32)
        out = out + p[:, None] * pltriton.load(v, mask=live, other=0.0).astype(jnp.float32)
    pltriton.store(o_ref, out.astype(o_ref.dtype), mask=live)


def fused(q, keys, values, ck, cv, valid, scale: float, interpret: bool = False):
    """:func:`xla` as one Pallas kernel (Triton on a CUDA GPU; ``interpret`` runs it anywhere, for tests)."""
    N, H, D = q.shape
    T = ck.shape[0]
    t_pad = max(16, 1 << (T - 1).bit_length())  # a power of two, >= 16 for Triton's dot
    pad = [(0, t_pad - T), (0, 0), (0, 0)]
    ck, cv = jnp.pad(ck.astype(q.dtype), pad), jnp.pad(cv.astype(q.dtype), pad)
    valid = jnp.pad(valid.astype(jnp.int32), (0, t_pad - T))
    tile = pl.BlockSpec((TILE, None, D), lambda i, h: (i, h, 0))
    ctx = pl.BlockSpec((t_pad, None, D), lambda i, h: (0, h, 0))
    n_own = len(keys)
    return pl.pallas_call(
        functools.partial(_kernel, n_own=n_own, n=N, scale=scale),
        out_shape=jax.ShapeDtypeStruct(q.shape, q.dtype),
        grid=(pl.cdiv(N, TILE), H),
        in_specs=[tile, ctx, ctx, pl.BlockSpec((t_pad,), lambda i, h: (0,))] + [tile] * (2 * n_own),
        out_specs=tile,
        compiler_params=pltriton.CompilerParams(num_warps=4, num_stages=1),
        interpret=interpret,
        name="context_attention",
    )(q, ck, cv, valid, *keys, *values)


def attention(q, keys, values, ck, cv, valid, scale: float):
    """The fused kernel on CUDA GPUs, the XLA form elsewhere (chosen when the program is lowered)."""
    args = (q, tuple(keys), tuple(values), ck, cv, valid)
    plain = lambda q, k, v, ck, cv, m: xla(q, k, v, ck, cv, m, scale)  # noqa: E731
    kernel = lambda q, k, v, ck, cv, m: fused(q, k, v, ck, cv, m, scale)  # noqa: E731
    return jax.lax.platform_dependent(*args, cuda=kernel, default=plain)
