"""Building blocks shared by both world models: conv encoder/decoder, MLP, a PyTorch-layout GRU cell.

Images are channels-last (..., H, W, C). Convolutions use VALID padding so the sizes of the anchors
(64 -> 31 -> 14 -> 6 -> 2 down, 1 -> 5 -> 13 -> 30 -> 64 up) and their parameter counts carry over exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from worldmodel.config import DecoderConfig, EncoderConfig

ACTS = {"relu": jax.nn.relu, "elu": jax.nn.elu}


def dropout(x, rate: float, key):
    """Inverted dropout; identity when ``key`` is None (evaluation) or rate is 0."""
    if key is None or rate == 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0)


def _flat_apply(fn, x, event_dims: int):
    """Apply ``fn`` to ``x`` with all leading (batch, time) axes folded into one."""
    lead = x.shape[: x.ndim - event_dims]
    y = fn(x.reshape((-1,) + x.shape[x.ndim - event_dims:]))
    return y.reshape(lead + y.shape[1:])


class MLP(nnx.Module):
    """Dense layers ``dims[0] -> ... -> dims[-1]`` with an activation between (none after the last)."""

    def __init__(self, dims, act: str, *, rngs: nnx.Rngs):
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
        self.act = act

    def __call__(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = ACTS[self.act](x)
        return x


class ConvEncoder(nnx.Module):
    """(..., H, W, C) images -> (..., embed) flattened float32 conv features, computed in ``dtype``."""

    def __init__(self, in_channels: int, cfg: EncoderConfig, *, dtype=jnp.float32, rngs: nnx.Rngs):
        chans = (in_channels,) + tuple(cfg.channels)
        self.convs = nnx.List([
            nnx.Conv(a, b, (k, k), strides=(cfg.stride, cfg.stride), padding="VALID", dtype=dtype, rngs=rngs)
            for a, b, k in zip(chans[:-1], chans[1:], cfg.kernels)
        ])
        self.act = cfg.act

    def __call__(self, images):
        def run(x):
            for conv in self.convs:
                x = ACTS[self.act](conv(x))
            return x.reshape(x.shape[0], -1).astype(jnp.float32)

        return _flat_apply(run, images, 3)


class ConvDecoder(nnx.Module):
    """(..., features) -> (..., H, W, C) float32 image means: dense to a 1x1 map, then transposed convs, computed
    in ``dtype``."""

    def __init__(self, in_dim: int, out_channels: int, cfg: DecoderConfig, *, dtype=jnp.float32,
                 rngs: nnx.Rngs):
        self.dense = nnx.Linear(in_dim, cfg.embed, dtype=dtype, rngs=rngs)
        chans = (cfg.embed,) + tuple(cfg.channels) + (out_channels,)
        self.deconvs = nnx.List([
            nnx.ConvTranspose(a, b, (k, k), strides=(cfg.stride, cfg.stride), padding="VALID", dtype=dtype,
                              rngs=rngs)
            for a, b, k in zip(chans[:-1], chans[1:], cfg.kernels)
        ])
        self.act = cfg.act

    def __call__(self, features):
        def run(x):
            # No activation between the dense layer and the first deconv, as in both anchors.
            x = self.dense(x)[:, None, None, :]
            for i, deconv in enumerate(self.deconvs):
                x = deconv(x)
                if i < len(self.deconvs) - 1:
                    x = ACTS[self.act](x)
            return x.astype(jnp.float32)

        return _flat_apply(run, features, 1)


class GRUCell(nnx.Module):
    """GRU with separate input and hidden biases (PyTorch's layout, which Table 3.1's 241,200 counts)."""

    def __init__(self, in_dim: int, hidden: int, *, rngs: nnx.Rngs):
        self.ih = nnx.Linear(in_dim, 3 * hidden, rngs=rngs)
        self.hh = nnx.Linear(hidden, 3 * hidden, kernel_init=nnx.initializers.orthogonal(), rngs=rngs)

    def __call__(self, x, h, hh=None):
        """``hh``: ``self.hh(h)`` if already computed (it broadcasts: one shared state, many inputs)."""
        xr, xz, xn = jnp.split(self.ih(x), 3, axis=-1)
        hr, hz, hn = jnp.split(self.hh(h) if hh is None else hh, 3, axis=-1)
        r = jax.nn.sigmoid(xr + hr)
        z = jax.nn.sigmoid(xz + hz)
        n = jnp.tanh(xn + r * hn)
        return (1.0 - z) * n + z * h


def count_params(module: nnx.Module) -> int:
    """Number of trainable scalars in ``module`` (works on abstract modules from ``nnx.eval_shape``)."""
    return int(sum(x.size for x in jax.tree.leaves(nnx.state(module, nnx.Param))))
