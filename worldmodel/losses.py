"""Training objective of both world models.

Normalisation (per time step): every term is a mean over the batch's (sequence, time step) pairs of a per-step
quantity; image terms sum over the step's pixels and channels first. Reward terms skip episode-start steps, which
have no incoming reward. (TransDreamer instead divides sums over time by a fixed 15; PlaNet means over B x T as here.)

* image: ``mse`` = squared error summed over pixels (PlaNet) or ``nll`` = Gaussian negative log-likelihood with
  fixed sigma, constant included (TransDreamer).
* reward: ``mse`` = squared error, or ``nll`` = unit-sigma Gaussian negative log-likelihood.
* KL with balancing: ``kl_scale * ((1 - b) * max(KL(q || sg p), free) + b * max(KL(sg q || p), free))`` with
  b = ``kl_balance`` (the share of the gradient that moves the prior) and free nats applied to the batch mean.
* prior reward (``prior_reward_scale`` > 0, off by default): the reward term again on the prior states (prior mean,
  the states imagination gives the planner's reward), its gradient reaching the prior and the transition.
* RSSM latent overshooting (distance D >= 2): ``overshooting_scale * warmup(step) * max(mean KL, free)`` over
  valid (t, d = 2..D) pairs, the posterior target held fixed.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from worldmodel import dists
from worldmodel.config import LossConfig, ModelConfig


def _masked_mean(x, mask):
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def image_loss(pred, target, kind: str, sigma: float):
    err = jnp.sum((pred - target) ** 2, axis=(-3, -2, -1))
    if kind == "mse":
        return err
    n = math.prod(target.shape[-3:])
    return 0.5 * err / sigma**2 + n * (math.log(sigma) + 0.5 * math.log(2 * math.pi))


def reward_loss(pred, target, kind: str):
    err = (pred - target) ** 2
    return err if kind == "mse" else 0.5 * err + 0.5 * math.log(2 * math.pi)


def balanced_kl(post, prior, valid, cfg: LossConfig):
    """KL-balanced, free-nats-clipped KL loss and the raw mean KL."""
    q, p = dists.stats_of(post), dists.stats_of(prior)
    lhs = _masked_mean(dists.kl(q, dists.stop_gradient(p)), valid)
    rhs = _masked_mean(dists.kl(dists.stop_gradient(q), p), valid)
    b = cfg.kl_balance
    loss = (1 - b) * jnp.maximum(lhs, cfg.free_nats) + b * jnp.maximum(rhs, cfg.free_nats)
    return cfg.kl_scale * loss, lhs


def world_model_loss(model, batch, key, step, model_cfg: ModelConfig, cfg: LossConfig):
    """Scalar loss and a dict of scalar metrics for one batch (see :mod:`worldmodel.data` for its fields)."""
    k_post, k_drop, k_os = jax.random.split(key, 3)
    is_first = batch["is_first"].at[:, 0].set(True)
    post, prior, _ = model.infer(batch["images"], batch["actions"], is_first, k_post,
                                 dropout_key=k_drop)
    feat = dists.features(post)
    recon = model.decoder(feat)
    dec = model_cfg.decoder
    img = jnp.mean(image_loss(recon, batch["targets"], dec.loss, dec.sigma))
    r_pred = model.reward_head(feat)[..., 0]
    r_valid = ~is_first
    rew = _masked_mean(reward_loss(r_pred, batch["rewards"], model_cfg.reward.loss), r_valid)
    everywhere = jnp.ones_like(is_first)
    kl_loss, kl_raw = balanced_kl(post, prior, everywhere, cfg)
    loss = cfg.image_scale * img + cfg.reward_scale * rew + kl_loss
    metrics = {
        "image_loss": img,
        "reward_loss": rew,
        "kl_loss": kl_loss,
        "kl": kl_raw,
        "image_mse": jnp.mean((recon - batch["targets"]) ** 2),
        "reward_mse": _masked_mean((r_pred - batch["rewards"]) ** 2, r_valid),
        "post_entropy": jnp.mean(dists.entropy(dists.stats_of(post))),
        "prior_entropy": jnp.mean(dists.entropy(dists.stats_of(prior))),
    }
    if cfg.prior_reward_scale > 0:  # the reward of the states imagination produces (prior mean), as planning scores it
        r_prior = model.reward_head(dists.features(prior))[..., 0]
        prior_rew = _masked_mean(reward_loss(r_prior, batch["rewards"], model_cfg.reward.loss), r_valid)
        loss = loss + cfg.prior_reward_scale * prior_rew
        metrics["prior_reward_loss"] = prior_rew
        metrics["prior_reward_mse"] = _masked_mean((r_prior - batch["rewards"]) ** 2, r_valid)
    if model.kind == "rssm" and cfg.overshooting_distance >= 2:
        terms = model.overshoot(post, batch["actions"], is_first, cfg.overshooting_distance, k_os)
        kls = jnp.stack([k for k, _ in terms])
        valid = jnp.stack([v for _, v in terms])
        os_kl = _masked_mean(kls, valid)
        warm = 1.0 if cfg.overshooting_warmup == 0 else jnp.minimum(1.0, (step + 1) / cfg.overshooting_warmup)
        os_loss = cfg.overshooting_scale * warm * jnp.maximum(os_kl, cfg.free_nats)
        loss = loss + os_loss
        metrics["overshoot_loss"] = os_loss
    metrics["loss"] = loss
    return loss, metrics
