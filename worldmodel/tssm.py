"""Transformer state-space model: the dissertation's TransDreamer adaptation (REFERENCE §5).

* Posterior q(z_t | e_t) from the observation embedding alone, so all posteriors of a sequence come in parallel.
* Token x_t = elu(W [z_{t-1}, a_t]) (z_{-1} = 0 and a = 0 at an episode start), plus sinusoidal position
  (sin block, then cos block) counted from the episode's first visible step.
* Causal pre-LayerNorm transformer; attention never crosses an episode boundary; no final LayerNorm;
  h_t = last layer's output; prior p(z_t | h_t) from an MLP. Gaussian std = 2 sigmoid(x / 2), or 32 x 32
  categoricals with straight-through samples.
* ``imagine`` extends the observed keys/values (the context) with a cache of the imagined steps.

Dropout (rate ``tssm.dropout``) acts on the transformer input, after each attention output and after each FFN,
only when a dropout key is given (training).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import nnx

from worldmodel import context_attention, dists
from worldmodel.add_norm import add_norm
from worldmodel.base import WorldModel, broadcast_context, segment_starts
from worldmodel.config import ACTION_DIM, ModelConfig, TSSMConfig
from worldmodel.layers import MLP, ConvDecoder, ConvEncoder, dense, dropout, elu, linear, linear_on_parts


# Imagination horizons up to this run as an unrolled loop without preallocated caches (see TSSM.imagine).
UNROLL = 4


def sinusoid(pos, dim: int):
    """Sinusoidal position code (..., dim): sin block then cos block."""
    inv_freq = 1.0 / (10000.0 ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))
    ang = pos[..., None].astype(jnp.float32) * inv_freq
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


class Block(nnx.Module):
    """Pre-LN layer: x + Attn(LN(x)); x + FFN(LN(x)). Projections q, k, v, out have no bias.

    The projections compute in ``dtype``; the residual stream, projections' outputs and attention values are
    ``act_dtype``; LayerNorm statistics and attention scores are float32 either way.
    """

    def __init__(self, cfg: TSSMConfig, *, dtype=jnp.float32, act_dtype=jnp.float32, rngs: nnx.Rngs):
        d, w = cfg.d_model, cfg.heads * cfg.head_dim
        self.cfg = cfg
        lin = functools.partial(linear, dtype=dtype, out_dtype=act_dtype, rngs=rngs)
        self.ln_attn = nnx.LayerNorm(d, dtype=act_dtype, rngs=rngs)
        self.q = lin(d, w, use_bias=False)
        self.k = lin(d, w, use_bias=False)
        self.v = lin(d, w, use_bias=False)
        self.out = lin(w, d, use_bias=False)
        self.ln_ffn = nnx.LayerNorm(d, dtype=act_dtype, rngs=rngs)
        self.ffn_in = lin(d, cfg.ffn)
        self.ffn_out = lin(cfg.ffn, d)

    def project(self, xn):
        """q, k, v (..., heads, head_dim) of the normalised input xn."""
        shape = xn.shape[:-1] + (self.cfg.heads, self.cfg.head_dim)
        return tuple(lin(xn).reshape(shape) for lin in (self.q, self.k, self.v))

    def project_stacked(self, xn):
        """q, k and v as one (..., 3, heads, head_dim) array from one matmul."""
        shape = xn.shape[:-1] + (3, self.cfg.heads, self.cfg.head_dim)
        stored = getattr(self, "qkv_kernel", None)  # set by TSSM.fuse_weights in inference copies
        kernel = self.stacked_kernel() if stored is None else stored[...]
        return dense(self.q, xn, kernel, None).reshape(shape)

    def stacked_kernel(self):
        """The q, k and v kernels side by side (the projections have no bias)."""
        return jnp.concatenate([lin.kernel[...] for lin in (self.q, self.k, self.v)], 1)

    def attended(self, attn):
        """The attention sub-layer's output for values ``attn`` (..., heads, head_dim)."""
        return self.out(attn.reshape(attn.shape[:-2] + (-1,)))

    def ffn(self, xn):
        return self.ffn_out(jax.nn.relu(self.ffn_in(xn)))

    def finish(self, x, attn, keys):
        """Residual updates after attention values ``attn`` (..., heads, head_dim) were computed."""
        k1, k2 = (None, None) if keys is None else keys
        x = x + dropout(self.attended(attn), self.cfg.dropout, k1)
        return x + dropout(self.ffn(self.ln_ffn(x)), self.cfg.dropout, k2)


class TSSM(WorldModel):
    kind = "tssm"

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        t = cfg.tssm
        self.cfg = cfg
        dtype, act = jnp.dtype(cfg.compute_dtype), jnp.dtype(cfg.activation_dtype)
        self.encoder = ConvEncoder(cfg.image.in_channels, cfg.encoder, dtype=dtype, rngs=rngs)
        stat_dim = 2 * t.stoch_size if t.stoch == "gaussian" else t.stoch_flat
        mlp = functools.partial(MLP, dtype=dtype, act_dtype=act, rngs=rngs)
        self.post_net = mlp([cfg.embed_dim, t.hidden, stat_dim], "elu")
        self.token_net = linear(t.stoch_flat + ACTION_DIM, t.d_model, dtype=dtype, out_dtype=act, rngs=rngs)
        self.blocks = nnx.List([Block(t, dtype=dtype, act_dtype=act, rngs=rngs) for _ in range(t.layers)])
        self.prior_net = mlp([t.d_model, t.hidden, stat_dim], "elu")
        self.decoder = ConvDecoder(cfg.feature_dim, cfg.image.out_channels, cfg.decoder, dtype=dtype, rngs=rngs)
        rw = cfg.reward
        self.reward_head = mlp([cfg.feature_dim] + [rw.units] * rw.layers + [1], rw.act)

    def param_groups(self):
        groups = {"encoder": [self.encoder]}
        for i, blk in enumerate(self.blocks):
            groups[f"transition.transformer.layer{i}"] = [blk]
        groups["transition.mlps"] = [self.post_net, self.token_net, self.prior_net]
        groups["decoder"] = [self.decoder]
        groups["reward"] = [self.reward_head]
        return groups

    def fuse_weights(self):
        for blk in self.blocks:
            blk.qkv_kernel = nnx.Variable(blk.stacked_kernel())

    # -- pieces ---------------------------------------------------------------------------------------------
    def _stats(self, raw):
        t = self.cfg.tssm
        if t.stoch == "gaussian":
            return dists.gaussian_stats(raw, None)
        return dists.categorical_stats(raw, t.stoch_size, t.classes)

    def _noise(self, key, lead):
        """N(0, 1) or Gumbel noise for ``lead`` latents, or None (the mode) without a key."""
        t = self.cfg.tssm
        if key is None:
            return None
        if t.stoch == "gaussian":
            return jax.random.normal(key, lead + (t.stoch_size,))
        return jax.random.gumbel(key, lead + (t.stoch_size, t.classes))

    def _token(self, z_prev, a, pos):
        """Token for latents z_prev and actions a; z_prev may have batch 1 (a shared context) against a's B."""
        x = elu(linear_on_parts(self.token_net, (z_prev, a)))
        return x + sinusoid(pos, self.cfg.tssm.d_model).astype(x.dtype)

    def _layer_keys(self, key):
        if key is None:
            return None, [None] * len(self.blocks)
        keys = jax.random.split(key, 1 + 3 * len(self.blocks))
        return keys[0], [(keys[1 + 3 * i], keys[2 + 3 * i], keys[3 + 3 * i]) for i in range(len(self.blocks))]

    def transformer(self, x, mask, dropout_key=None):
        """Full-sequence pass: x (B, T, d), mask (B, T, T) -> (last layer (B, T, d), keys, values (B, L, T, H, Dh))."""
        t = self.cfg.tssm
        k_in, layer_keys = self._layer_keys(dropout_key)
        x = dropout(x, t.dropout, k_in)
        scale = 1.0 / math.sqrt(t.head_dim)
        ks, vs = [], []
        for blk, lk in zip(self.blocks, layer_keys):
            q, k, v = blk.project(blk.ln_attn(x))
            scores = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
            scores = jnp.where(mask[:, None], scores, -1e30)
            probs = dropout(jax.nn.softmax(scores, -1), t.attn_dropout, None if lk is None else lk[2])
            attn = jnp.einsum("bhqk,bkhd->bqhd", probs.astype(v.dtype), v, preferred_element_type=jnp.float32)
            attn = attn.astype(v.dtype)
            x = blk.finish(x, attn, None if lk is None else lk[:2])
            ks.append(k)
            vs.append(v)
        return x, jnp.stack(ks, 1), jnp.stack(vs, 1)

    def _tokens(self, z_post, actions, first):
        """Tokens, positions and attention mask for observed steps."""
        B, T = actions.shape[:2]
        z_prev = jnp.concatenate([jnp.zeros_like(z_post[:, :1]), z_post[:, :-1]], 1)
        keep = (~first)[..., None].astype(z_post.dtype)
        steps = jnp.arange(T)
        start = jax.lax.cummax(jnp.where(first, steps, 0), axis=1)
        pos = steps - start
        seg = jnp.cumsum(first, axis=1)
        mask = (seg[:, :, None] == seg[:, None, :]) & (steps[:, None] >= steps[None, :])
        return self._token(z_prev * keep, actions * keep, pos), pos, seg, mask

    # -- interface -----------------------------------------------------------------------------------------
    def infer(self, images, actions, is_first, key=None, dropout_key=None):
        B, T = images.shape[:2]
        first = segment_starts(is_first)
        post = self._stats(self.post_net(self.encoder(images)))
        z_post = dists.sample_with(post, self._noise(key, (B, T)))
        tokens, pos, seg, mask = self._tokens(z_post, actions, first)
        h, ks, vs = self.transformer(tokens, mask, dropout_key)
        prior = self._stats(self.prior_net(h))
        post_states = {"deter": h, "stoch": z_post, **post}
        prior_states = {"deter": h, "stoch": dists.sample(prior, None), **prior}
        context = {
            "k": ks, "v": vs,
            "valid": seg == seg[:, -1:],  # observed steps of the last episode only
            "stoch": z_post[:, -1],
            "pos": pos[:, -1] + 1,
        }
        return post_states, prior_states, context

    def imagine(self, context, actions, key=None):
        """Prior states for ``actions`` (B, K, 4) from a context: each imagined token attends to the observed
        keys/values and to the imagined ones before it. Horizons up to ``UNROLL`` (planning: the default CEM
        horizon is 1) run as a Python loop whose caches grow by concatenation; longer ones as a scan over
        preallocated caches. Why two: at the CEM's horizon 1 the scan's zero-filled (B, K, heads, head_dim) caches
        and their updates are pure overhead (docs/benchmarks.md, planners). In the loop, candidates that share
        one context attend through :mod:`worldmodel.context_attention` (a fused kernel on CUDA GPUs)."""
        t = self.cfg.tssm
        B, K = actions.shape[:2]
        shared = context["k"].shape[0] == 1 and B != 1  # broadcast the observed history lazily
        if not shared:
            context = broadcast_context(context, B)
        ck, cv, valid = context["k"], context["v"], context["valid"]
        pos0 = jnp.broadcast_to(context["pos"], (B,))
        z0 = context["stoch"]  # batch 1 when shared: its share of the first token is computed once
        scale = 1.0 / math.sqrt(t.head_dim)

        def attend(li, q, kn, vn, ok):
            """Attention of q (B, H, Dh) over the context and the imagined keys kn (B, n, H, Dh) where ok (n,)."""
            if shared:
                return context_attention.xla(q, kn, vn, ok, ck[0, li], cv[0, li], valid[0], scale)
            return context_attention.xla(q, kn, vn, ok, ck[:, li], cv[:, li], valid, scale)

        def step(z, a, eps, i, attend_step):
            """One imagined step; ``attend_step(li, xn)`` adds the step's key/value at layer li (from the
            normalised layer input xn) to its cache and returns the attention output of the step's queries.
            Each residual add is fused with the LayerNorm after it (:mod:`worldmodel.add_norm`)."""
            x, y = self._token(z, a, pos0 + i), None
            for li, blk in enumerate(self.blocks):
                x, xn = add_norm(blk.ln_attn, x, y)
                x, xn = add_norm(blk.ln_ffn, x, blk.attended(attend_step(li, xn)))
                y = blk.ffn(xn)
            x = x + y
            prior = self._stats(self.prior_net(x))
            z = dists.sample_with(prior, eps)
            return z, {"deter": x, "stoch": z, **prior}

        eps = self._noise(key, (K, B))
        if K <= UNROLL:
            keys, values = [[] for _ in self.blocks], [[] for _ in self.blocks]

            def grow(li, xn):
                blk = self.blocks[li]
                if shared:  # the planner's case: one fused kernel on a CUDA GPU
                    out, k, v = context_attention.attention(blk.project, blk.project_stacked, xn, keys[li],
                                                            values[li], ck[0, li], cv[0, li], valid[0], scale)
                else:
                    q, k, v = blk.project(xn)  # (B, H, Dh)
                    out = attend(li, q, jnp.stack(keys[li] + [k], 1), jnp.stack(values[li] + [v], 1),
                                 jnp.ones(len(keys[li]) + 1, bool))
                keys[li].append(k)
                values[li].append(v)
                return out

            z, out = z0, []
            for i in range(K):
                z, o = step(z, actions[:, i], None if eps is None else eps[i], i, grow)
                out.append(o)
            return jax.tree.map(lambda *xs: jnp.stack(xs, 1), *out)

        slots = jnp.arange(K)

        def body(carry, xs):
            z, nk, nv = carry
            a, e, i = xs
            nk, nv = list(nk), list(nv)

            def write(li, xn):
                q, k, v = self.blocks[li].project(xn)
                nk[li], nv[li] = nk[li].at[:, i].set(k), nv[li].at[:, i].set(v)
                return attend(li, q, nk[li], nv[li], slots <= i)

            z, o = step(z, a, e, i, write)
            return (z, tuple(nk), tuple(nv)), o

        buf = tuple(jnp.zeros((B, K, t.heads, t.head_dim), ck.dtype) for _ in self.blocks)
        z0 = jnp.broadcast_to(z0, (B,) + z0.shape[1:])  # a scan's carry keeps its shape
        _, states = jax.lax.scan(body, (z0, buf, buf), (jnp.swapaxes(actions, 0, 1), eps, slots))
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), states)

    def imagine_uncached(self, images, actions, is_first, future, key=None):
        """Reference imagination without a cache: re-runs the whole token sequence each step (TransDreamer's
        way). Uses the posterior mode for the observed steps and the same noise as :meth:`imagine`."""
        B, T = images.shape[:2]
        K = future.shape[1]
        first = segment_starts(is_first)
        post = self._stats(self.post_net(self.encoder(images)))
        z_post = dists.sample(post, None)
        tokens, pos, seg, _ = self._tokens(z_post, actions, first)
        eps = self._noise(key, (K, B))
        z, p = z_post[:, -1], pos[:, -1] + 1
        seg_all = seg
        out = []
        for i in range(K):
            tokens = jnp.concatenate([tokens, self._token(z, future[:, i], p + i)[:, None]], 1)
            seg_all = jnp.concatenate([seg_all, seg[:, -1:]], 1)
            n = tokens.shape[1]
            causal = jnp.arange(n)[:, None] >= jnp.arange(n)[None, :]
            mask = (seg_all[:, :, None] == seg_all[:, None, :]) & causal
            h = self.transformer(tokens, mask)[0][:, -1]
            prior = self._stats(self.prior_net(h))
            z = dists.sample_with(prior, None if eps is None else eps[i])
            out.append({"deter": h, "stoch": z, **prior})
        return jax.tree.map(lambda *xs: jnp.stack(xs, 1), *out)
