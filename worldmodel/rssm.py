"""Recurrent state-space model as in PlaNet-ClothPick (REFERENCE §4, dissertation Table 3.1).

h_t = GRU(h_{t-1}, relu(W [z_{t-1}, a_t])); prior p(z_t | h_t) and posterior q(z_t | h_t, e_t) are one-hidden-layer
MLPs giving a Gaussian with softplus std + min_std. At an episode start (h, z, a) of the previous step are zero,
so a sequence that spans two episodes gives the second exactly what it would get alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from worldmodel import dists
from worldmodel.base import WorldModel, segment_starts
from worldmodel.config import ACTION_DIM, ModelConfig
from worldmodel.layers import MLP, ConvDecoder, ConvEncoder, GRUCell, linear, linear_blocks, linear_on_parts


class RSSM(WorldModel):
    kind = "rssm"

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        r = cfg.rssm
        self.cfg = cfg
        dtype = jnp.dtype(cfg.compute_dtype)
        self.encoder = ConvEncoder(cfg.image.in_channels, cfg.encoder, dtype=dtype, rngs=rngs)
        self.embed_state_action = linear(r.stoch + ACTION_DIM, r.hidden, dtype=dtype, rngs=rngs)
        self.gru = GRUCell(r.hidden, r.deter, dtype=dtype, rngs=rngs)
        self.prior_hidden = linear(r.deter, r.hidden, dtype=dtype, rngs=rngs)
        self.prior_out = linear(r.hidden, 2 * r.stoch, dtype=dtype, rngs=rngs)
        self.post_hidden = linear(r.deter + cfg.embed_dim, r.hidden, dtype=dtype, rngs=rngs)
        self.post_out = linear(r.hidden, 2 * r.stoch, dtype=dtype, rngs=rngs)
        self.decoder = ConvDecoder(cfg.feature_dim, cfg.image.out_channels, cfg.decoder, dtype=dtype, rngs=rngs)
        rw = cfg.reward
        self.reward_head = MLP([cfg.feature_dim] + [rw.units] * rw.layers + [1], rw.act, dtype=dtype,
                               act_dtype=jnp.dtype(cfg.activation_dtype), rngs=rngs)

    def param_groups(self):
        return {
            "encoder": [self.encoder],
            "transition.gru": [self.gru],
            "transition.mlps": [self.embed_state_action, self.prior_hidden, self.prior_out,
                                self.post_hidden, self.post_out],
            "decoder": [self.decoder],
            "reward": [self.reward_head],
        }

    # -- transition pieces -------------------------------------------------------------------------------------
    def _advance(self, h, z, a):
        return self.gru(jax.nn.relu(self.embed_state_action(jnp.concatenate([z, a], -1))), h)

    def _prior(self, h):
        mean, raw_std = linear_blocks(self.prior_out, jax.nn.relu(self.prior_hidden(h)), 2)
        return dists.gaussian_stats((mean, raw_std), self.cfg.rssm.min_std)

    def _post(self, h, embed_part):
        # The embedding's share of the first posterior layer is precomputed for all steps (embed_part).
        deter = self.cfg.rssm.deter
        x = h @ self.post_hidden.kernel[...][:deter] + embed_part
        return dists.gaussian_stats(self.post_out(jax.nn.relu(x)), self.cfg.rssm.min_std)

    def _noise(self, key, batch, steps):
        """(steps, batch, stoch) N(0, 1) noise, or None (the mode) without a key."""
        return None if key is None else jax.random.normal(key, (steps, batch, self.cfg.rssm.stoch))

    # -- interface -----------------------------------------------------------------------------------------------
    def infer(self, images, actions, is_first, key=None, dropout_key=None):
        B, T = images.shape[:2]
        first = segment_starts(is_first)
        embed = self.encoder(images)
        embed_part = embed @ self.post_hidden.kernel[...][self.cfg.rssm.deter:] + self.post_hidden.bias[...]
        r = self.cfg.rssm
        h0, z0 = jnp.zeros((B, r.deter)), jnp.zeros((B, r.stoch))

        def step(carry, xs):
            h, z = carry
            a, f, e, eps = xs
            keep = (~f)[:, None].astype(h.dtype)
            h = self._advance(h * keep, z * keep, a * keep)
            prior = self._prior(h)
            post = self._post(h, e)
            z = dists.sample_with(post, eps)
            return (h, z), (h, z, post, prior)

        xs = (jnp.swapaxes(actions, 0, 1), first.T, jnp.swapaxes(embed_part, 0, 1), self._noise(key, B, T))
        (h, z), (hs, zs, post, prior) = jax.lax.scan(step, (h0, z0), xs, unroll=r.unroll)
        sw = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
        hs, zs, post, prior = sw(hs), sw(zs), jax.tree.map(sw, post), jax.tree.map(sw, prior)
        post_states = {"deter": hs, "stoch": zs, **post}
        prior_states = {"deter": hs, "stoch": prior["mean"], **prior}
        return post_states, prior_states, {"deter": h, "stoch": z}

    def imagine(self, context, actions, key=None):
        B, K = actions.shape[:2]
        noise = self._noise(key, B, K)

        def step(carry, xs):
            h, z = carry
            a, eps = xs
            h = self._advance(h, z, a)
            prior = self._prior(h)
            z = dists.sample_with(prior, eps)
            return (h, z), {"deter": h, "stoch": z, **prior}

        # First step: a shared (batch-1) context's hidden projection is computed once, not per candidate.
        h0, z0 = context["deter"], context["stoch"]
        x = jax.nn.relu(linear_on_parts(self.embed_state_action, (z0, actions[:, 0])))  # z0's share once
        h = self.gru(x, jnp.broadcast_to(h0, (B,) + h0.shape[1:]), hh=self.gru.hh(h0))
        prior = self._prior(h)
        z = dists.sample_with(prior, None if noise is None else noise[0])
        first = {"deter": h, "stoch": z, **prior}
        xs = (jnp.swapaxes(actions[:, 1:], 0, 1), None if noise is None else noise[1:])
        _, rest = jax.lax.scan(step, (h, z), xs)
        return jax.tree.map(lambda f, r: jnp.concatenate([f[:, None], jnp.swapaxes(r, 0, 1)], 1), first, rest)

    def overshoot(self, post, actions, is_first, distance: int, key=None):
        """Latent overshooting KLs: for d = 2..distance, KL(sg q_{t+d} || p(z_{t+d} | q_t, a_{t+1..t+d})).

        Returns a list of (kl (B, T), valid (B, T)); a pair is invalid where t + d leaves the sequence or an
        episode starts in (t, t + d].
        """
        B, T = actions.shape[:2]
        first = segment_starts(is_first)
        h, z = post["deter"], post["stoch"]
        valid = jnp.ones((B, T), bool)
        target = dists.stop_gradient(dists.stats_of(post))
        out = []
        keys = [None] * distance if key is None else list(jax.random.split(key, distance))
        for d in range(1, distance + 1):
            shift = lambda x, fill: jnp.concatenate(  # noqa: E731
                [x[:, d:], jnp.full((B, d) + x.shape[2:], fill, x.dtype)], axis=1)
            a = shift(actions, 0)
            valid = valid & ~shift(first, True)
            h = self._advance(h, z, a)
            prior = self._prior(h)
            z = dists.sample(prior, keys[d - 1])
            if d >= 2:
                tgt = jax.tree.map(lambda x: shift(x, 1), target)
                out.append((dists.kl(tgt, prior), valid))
        return out
