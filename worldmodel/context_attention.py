"""Attention of imagined candidates over a shared observed context, in XLA or as one fused GPU kernel.

When the planner scores its candidates, every candidate's query attends to the same observed keys/values (the
context, computed once per control step) and to its own imagined ones. In XLA that is about eight kernels per
transformer layer (two batched matmuls against the context, the own-key scores, a concatenation, the softmax's
reductions, a split, the weighted sum) over the candidates' (N, heads, head_dim) arrays. On a CUDA GPU one Pallas
(Triton) kernel does it all per tile of candidates and head, reading q, k, v once and writing the result once
(docs/benchmarks.md, planners). Both forms compute the same function; the kernel is tested against the XLA form
in Pallas' interpret mode on the CPU. The kernel has no gradient: it serves planning, where nothing is
differentiated (training attends through ``TSSM.transformer``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

# Candidates per kernel program (one program per tile and head); a power of two, as Triton's blocks must be.
TILE = 64
# Tests set this to run the kernel in Pallas' interpret mode on any platform.
INTERPRET = False


def xla(q, kn, vn, ok, ck, cv, valid, scale: float):
    """Attention of q (N, H, D) over a context and the candidates' imagined keys kn, values vn (N, n, H, D), of
    which ok (n,) are visible. The context ck, cv is shared (T, H, D) with valid (T,), or per candidate
    (N, T, H, D) with valid (N, T). Returns (N, H, D) in vn's dtype."""
    ein = functools.partial(jnp.einsum, preferred_element_type=jnp.float32)
    shared = ck.ndim == 3
    s_ctx = ein("nhd,thd->nht" if shared else "nhd,nthd->nht", q, ck)
    m_ctx = valid[None, None, :] if shared else valid[:, None, :]
    s_new = ein("nhd,nthd->nht", q, kn)
    scores = jnp.concatenate([jnp.where(m_ctx, s_ctx, -1e30), jnp.where(ok[None, None], s_new, -1e30)], -1) * scale
    probs = jax.nn.softmax(scores, -1).astype(vn.dtype)
    p_ctx, p_new = probs[..., : ck.shape[-3]], probs[..., ck.shape[-3]:]
    attn = ein("nht,thd->nhd" if shared else "nht,nthd->nhd", p_ctx, cv)
    return (attn + ein("nht,nthd->nhd", p_new, vn)).astype(vn.dtype)


def _kernel(*refs, n_earlier: int, n: int, t: int, scale: float):
    q_ref, k_ref, v_ref, ck_ref, cv_ref, valid_ref = refs[:6]
    own_k = (k_ref,) + refs[6:6 + n_earlier]
    own_v = (v_ref,) + refs[6 + n_earlier:6 + 2 * n_earlier]
    o_ref = refs[-1]
    live = (pl.program_id(0) * TILE + jnp.arange(TILE) < n)[:, None]  # the last tile runs past the candidates
    steps = jnp.arange(ck_ref.shape[0]) < t  # the context's block runs past its t steps
    load = functools.partial(pltriton.load, other=0)
    q = load(q_ref, mask=live)
    s_ctx = pltriton.dot(q, load(ck_ref, mask=steps[:, None]).T)  # (TILE, T) float32
    s_ctx = jnp.where((load(valid_ref, mask=steps) > 0)[None, :], s_ctx, -1e30) * scale
    qf = q.astype(jnp.float32)
    s_own = [jnp.sum(qf * load(k, mask=live).astype(jnp.float32), axis=1) * scale for k in own_k]
    m = jnp.max(s_ctx, axis=1)
    for s in s_own:
        m = jnp.maximum(m, s)
    e_ctx = jnp.exp(s_ctx - m[:, None])
    e_own = [jnp.exp(s - m) for s in s_own]
    total = jnp.sum(e_ctx, axis=1)
    for e in e_own:
        total = total + e
    p_ctx = (e_ctx / total[:, None]).astype(q.dtype)
    out = pltriton.dot(p_ctx, load(cv_ref, mask=steps[:, None]))  # (TILE, D) float32
    for e, v in zip(e_own, own_v):
        p = (e / total).astype(q.dtype).astype(jnp.float32)
        out = out + p[:, None] * load(v, mask=live).astype(jnp.float32)
    pltriton.store(o_ref, out.astype(o_ref.dtype), mask=live)


def fused(qkv, keys, values, ck, cv, valid, scale: float, interpret: bool = False):
    """:func:`xla` with a shared context and every imagined step visible, as one Pallas kernel (Triton on a CUDA
    GPU; ``interpret`` runs it anywhere, for tests), with this step's queries, keys and values as one
    (N, 3, H, D) array and ``keys``, ``values`` the earlier steps' (N, H, D) each.
    One array, not three: separate operands would each be a copy of XLA's slice of the projection's output."""
    N, _, H, D = qkv.shape
    T = ck.shape[0]
    t_blk = max(16, 1 << (T - 1).bit_length())  # a power of two, >= 16 for Triton's dot
    part = lambda j: pl.BlockSpec((TILE, None, None, D), lambda i, h: (i, j, h, 0))  # noqa: E731
    tile = pl.BlockSpec((TILE, None, D), lambda i, h: (i, h, 0))
    ctx = pl.BlockSpec((t_blk, None, D), lambda i, h: (0, h, 0))
    n_earlier = len(keys)
    return pl.pallas_call(
        functools.partial(_kernel, n_earlier=n_earlier, n=N, t=T, scale=scale),
        out_shape=jax.ShapeDtypeStruct((N, H, D), qkv.dtype),
        grid=(pl.cdiv(N, TILE), H),
        in_specs=[part(0), part(1), part(2), ctx, ctx, pl.BlockSpec((t_blk,), lambda i, h: (0,))]
        + [tile] * (2 * n_earlier),
        out_specs=tile,
        compiler_params=pltriton.CompilerParams(num_warps=4, num_stages=1),
        interpret=interpret,
        name="context_attention",
    )(qkv, qkv, qkv, ck.astype(qkv.dtype), cv.astype(qkv.dtype), valid.astype(jnp.int32), *keys, *values)


def attention(project, project_stacked, x, keys, values, ck, cv, valid, scale: float):
    """This step's attention output and its keys and values, (N, H, D) each, from the candidates' layer input x:
    the fused kernel on CUDA GPUs, the XLA form elsewhere (chosen when the program is lowered). ``project(x)``
    gives q, k, v; ``project_stacked(x)`` the same as one (N, 3, H, D) array (one matmul), which the kernel
    reads; the XLA form keeps three matmuls, the stacked one was slower on the CPU (a TSSM CEM step of
    5000 x 10: 10.0-11.5 against 9.4-10.6 s)."""

    def plain(x, keys, values, ck, cv, valid):
        q, k, v = project(x)
        kn, vn = jnp.stack(list(keys) + [k], 1), jnp.stack(list(values) + [v], 1)
        return xla(q, kn, vn, jnp.ones(kn.shape[1], bool), ck, cv, valid, scale), k, v

    def kernel(x, keys, values, ck, cv, valid):
        qkv = project_stacked(x)
        return fused(qkv, keys, values, ck, cv, valid, scale, interpret=INTERPRET), qkv[:, 1], qkv[:, 2]

    args = (x, tuple(keys), tuple(values), ck, cv, valid)
    if INTERPRET:
        return kernel(*args)
    return jax.lax.platform_dependent(*args, cuda=kernel, default=plain)
