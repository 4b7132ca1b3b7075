"""World-model MPC: CEM over imagined roll-outs of a trained RSSM or TSSM, batched over envs, one jit.

Per control step and env the observed history (images and the actions that led into them) is encoded once into a
context (the RSSM's last state, or the TSSM's keys/values) that every candidate shares; each candidate plan is
imagined from it and scored by the negative sum of predicted rewards. The history sits at the end of a fixed
window of ``window`` steps (blank steps before it, ``is_first`` at its start), so the jitted function has one
shape for the whole episode.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from planners.cem import RANK_MAX_ENVS, CEMConfig, cem
from worldmodel import data as wdata
from worldmodel.checkpoint import CheckpointError, load_model
from worldmodel.layers import cast_to_compute_dtype


class PlannerError(ValueError):
    """A checkpoint that cannot drive the requested env (missing, or trained on other images)."""


@dataclasses.dataclass
class Plan:
    actions: np.ndarray  # (E, 4) first action of each env's plan
    plans: np.ndarray  # (E, horizon, 4)
    imagined: np.ndarray  # (E, H, W, 3) uint8: the decoded predicted next observation
    valid: np.ndarray  # (E, iterations) valid candidates per CEM iteration
    predicted_reward: np.ndarray  # (E,) predicted reward of the first step of the plan


def load_planner_model(path, image_size: int, precision: dict | None = None):
    """(model, config, step) of a checkpoint, checked against the env's observation size; ``precision``
    (``compute_dtype``, ``activation_dtype``) replaces the model's (the parameters are float32 either way)."""
    path = Path(path)
    if not path.exists():
        raise PlannerError(f"checkpoint {path} does not exist")
    try:
        model, cfg, step = load_model(path, **(precision or {}))
    except CheckpointError as e:
        raise PlannerError(str(e)) from None
    if cfg.model.image.size != image_size:
        raise PlannerError(f"checkpoint {path} was trained on {cfg.model.image.size}px images but the env "
                           f"observes {image_size}px (set the eval config's sim.image_size to match)")
    return model, cfg, step


def to_display(images, outputs):
    """Model output images (..., H, W, C) in [-0.5, 0.5] -> uint8 RGB (rgb channels, else the first as grey)."""
    x = jnp.clip((images + 0.5) * 255.0, 0, 255).astype(jnp.uint8)
    if outputs[0] == "rgb":
        return x[..., :3]
    return jnp.repeat(x[..., :1], 3, axis=-1)


class WorldModelPlanner:
    """Jitted batched CEM through a world model. ``plan`` takes the history window of every env."""

    def __init__(self, model, model_cfg, cem_cfg: CEMConfig, window: int):
        self.model_cfg = model_cfg
        self.image = model_cfg.model.image
        self.cem_cfg = cem_cfg
        self.window = window
        graphdef, params = nnx.split(model)
        # The candidates' roll-outs run inside CEM's loop through a copy whose weights are already in the compute
        # dtype and assembled (fuse_weights): done inside the jitted plan, XLA moves that work into the loop and
        # repeats it every iteration.
        rollout = nnx.clone(model)
        cast_to_compute_dtype(rollout)
        rollout.fuse_weights()
        rollout_def, rollout_params = nnx.split(rollout)
        # Passed to the jitted plan as a flat list: flattening the two nnx states cost 0.12 ms of host time per
        # call, more than the rest of the call's dispatch (0.1 ms; a Zen 5 CPU).
        self._params, tree = jax.tree.flatten((params, rollout_params))
        self._plan = jax.jit(self._build(graphdef, rollout_def, tree))

    def _build(self, graphdef, rollout_def, tree):
        cfg = self.cem_cfg

        def plan(leaves, images, actions, is_first, masks, keys, means):
            params = jax.tree.unflatten(tree, leaves)
            model, rollout = nnx.merge(graphdef, params[0]), nnx.merge(rollout_def, params[1])
            if means is None:
                means = jnp.zeros((images.shape[0], cfg.horizon, 4))
            rank_elites = images.shape[0] <= RANK_MAX_ENVS  # static: the envs planning at once

            def one(img, act, first, mask, key, mean):
                _, ctx = model.observe(img[None], act[None], first[None])

                def cost(cand, k):
                    states = rollout.imagine(ctx, cand, k if cfg.sample_imagination else None)
                    return -rollout.reward(states).sum(-1)

                best, info = cem(cost, key, cfg, mask, mean, rank_elites)
                nxt = model.imagine(ctx, best[None])
                return best, model.decode(jax.tree.map(lambda x: x[:, :1], nxt))[0, 0], info["valid"], \
                    model.reward(nxt)[0, 0]

            best, imagined, valid, rew = jax.vmap(one)(images, actions, is_first, masks, keys, means)
            return best, to_display(imagined, self.image.outputs), valid, rew

        return plan

    def images(self, obs) -> jax.Array:
        """The model's input stack for env observations (E, H, W, ...)."""
        return wdata.stack_images(obs, self.image.inputs, self.image)

    def plan(self, images, actions, is_first, masks, key, means=None) -> Plan:
        """images (E, window, H, W, C) float, actions (E, window, 4), is_first (E, window), masks (E, H, W)."""
        keys = jax.random.split(key, images.shape[0])
        best, imagined, valid, rew = jax.device_get(self._plan(self._params, images, actions, is_first, masks,
                                                               keys, means))  # one transfer
        return Plan(actions=best[:, 0], plans=best, imagined=imagined, valid=valid, predicted_reward=rew)


class History:
    """Each env's observed images and the actions that led into them, laid out at the end of a fixed window."""

    def __init__(self, window: int):
        self.window = window
        self.images: list[jax.Array] = []  # per step: (E, H, W, C) model floats
        self.actions: list[np.ndarray] = []  # per step: (E, 4), the action into that image (0 at the start)

    def reset(self, images) -> None:
        self.images = [images]
        self.actions = [np.zeros((images.shape[0], 4), np.float32)]

    def append(self, action, images) -> None:
        self.images.append(images)
        self.actions.append(np.asarray(action, np.float32))
        if len(self.images) > self.window:  # keep the latest steps; the model sees a truncated history
            self.images.pop(0)
            self.actions.pop(0)

    def arrays(self):
        n, w = len(self.images), self.window
        img = jnp.stack(self.images, 1)
        act = jnp.asarray(np.stack(self.actions, 1))
        pad = w - n
        img = jnp.pad(img, [(0, 0), (pad, 0)] + [(0, 0)] * (img.ndim - 2))
        act = jnp.pad(act, [(0, 0), (pad, 0), (0, 0)])
        first = jnp.zeros(img.shape[:2], bool).at[:, pad].set(True)
        return img, act, first
