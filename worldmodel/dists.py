"""Distributions of the stochastic latent z: diagonal Gaussian or independent categoricals.

A latent *state* is a dict pytree with ``deter`` (..., D), ``stoch`` (..., S) (categoricals flattened to
S = variables x classes) and the distribution's parameters: ``mean``/``std`` (Gaussian) or ``logits``
(..., variables, classes). Passing ``key=None`` to :func:`sample` returns the mode, which makes ``observe``
and ``imagine`` deterministic for evaluation and planning.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gaussian_stats(raw, min_std: float | None):
    """Split raw outputs (or take the pair (mean, raw std)) into mean and std: softplus + min_std (PlaNet) or
    2*sigmoid(x/2) (TransDreamer)."""
    mean, x = raw if isinstance(raw, tuple) else jnp.split(raw, 2, axis=-1)
    std = jax.nn.softplus(x) + min_std if min_std is not None else 2.0 * jax.nn.sigmoid(x / 2.0)
    return {"mean": mean, "std": std}


def categorical_stats(raw, variables: int, classes: int):
    return {"logits": raw.reshape(raw.shape[:-1] + (variables, classes))}


def noise(key, stats):
    """Noise that :func:`sample_with` turns into a sample: N(0, 1) (Gaussian) or Gumbel (categorical); None
    (the mode) when ``key`` is None.

    Drawing noise separately lets scans take it as input and lets two code paths (cached / uncached
    imagination) share exactly the same randomness.
    """
    if key is None:
        return None
    if "mean" in stats:
        return jax.random.normal(key, stats["mean"].shape)
    return jax.random.gumbel(key, stats["logits"].shape)


def sample_with(stats, eps):
    """Reparameterised Gaussian sample, or straight-through one-hot sample (Gumbel-max) of categoricals; the mode
    when ``eps`` is None. Why not zero noise for the mode: ``mean + std * 0`` still computes the std (a softplus
    over every candidate, 5 % of a CPU planning step), since XLA may not fold ``x * 0`` away."""
    if "mean" in stats:
        return stats["mean"] if eps is None else stats["mean"] + stats["std"] * eps
    logits = stats["logits"]
    probs = jax.nn.softmax(logits, axis=-1)
    onehot = jax.nn.one_hot(jnp.argmax(logits if eps is None else logits + eps, -1), logits.shape[-1],
                            dtype=logits.dtype)
    onehot = onehot + probs - jax.lax.stop_gradient(probs)
    return onehot.reshape(logits.shape[:-2] + (-1,))


def sample(stats, key):
    """A sample, or the mode when ``key`` is None."""
    return sample_with(stats, noise(key, stats))


def kl(q, p):
    """KL(q || p) summed over the latent dimensions."""
    if "mean" in q:
        var_ratio = (q["std"] / p["std"]) ** 2
        t = ((q["mean"] - p["mean"]) / p["std"]) ** 2
        return 0.5 * jnp.sum(var_ratio + t - 1.0 - jnp.log(var_ratio), axis=-1)
    lq = jax.nn.log_softmax(q["logits"], -1)
    lp = jax.nn.log_softmax(p["logits"], -1)
    return jnp.sum(jnp.exp(lq) * (lq - lp), axis=(-2, -1))


def entropy(stats):
    """Differential (Gaussian) or discrete (categorical) entropy summed over the latent dimensions."""
    if "mean" in stats:
        return jnp.sum(0.5 * jnp.log(2.0 * jnp.pi * jnp.e) + jnp.log(stats["std"]), axis=-1)
    lp = jax.nn.log_softmax(stats["logits"], -1)
    return -jnp.sum(jnp.exp(lp) * lp, axis=(-2, -1))


def stats_of(state):
    return {k: v for k, v in state.items() if k in ("mean", "std", "logits")}


def stop_gradient(stats):
    return jax.tree.map(jax.lax.stop_gradient, stats)


def features(state):
    """Decoder / reward input: [deter, stoch]."""
    return jnp.concatenate([state["deter"], state["stoch"]], axis=-1)
