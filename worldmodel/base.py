"""What both world models share: the planner-facing interface and the helpers built on it.

Time alignment (the model's convention): ``images[:, t]`` is observation o_t, ``actions[:, t]`` is the action that
led INTO o_t (zeros where ``is_first[:, t]``), and the reward predicted from state t is the reward earned by
arriving at o_t. :mod:`worldmodel.data` maps the dataset's (o_t, action[t] -> o_{t+1}, reward[t]) onto this by
shifting actions and rewards one step right inside each episode.

The first step of every sequence counts as an episode start whether or not ``is_first`` says so: nothing before it
is visible to the model.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from worldmodel import dists


class WorldModel(nnx.Module):
    """Interface: ``observe``, ``imagine``, ``decode``, ``reward`` (all jit-friendly pure functions of arrays).

    States are dict pytrees (:mod:`worldmodel.dists`); a context is a dict pytree whose leaves have a leading
    batch axis. A context with batch 1 may be given to ``imagine`` with actions of any batch size: it is
    broadcast without being recomputed.
    """

    kind: str

    def infer(self, images, actions, is_first, key=None, dropout_key=None):
        """(posterior states, prior states, context) over the T observed steps."""
        raise NotImplementedError

    def observe(self, images, actions, is_first, key=None):
        """Posterior states (B, T) for images (B, T, H, W, C) and actions (B, T, 4); plus a context for imagine.

        ``key=None`` uses the distributions' modes (deterministic); a key samples the posterior.
        """
        post, _, context = self.infer(images, actions, is_first, key)
        return post, context

    def fuse_weights(self) -> None:
        """Precompute, in place, weights that imagination would otherwise assemble on every call (XLA does not
        hoist them out of the planner's loop). For inference copies only: training updates the originals."""

    def imagine(self, context, actions, key=None):
        """Prior states (B, K) for future actions (B, K, 4), starting after the last observed step."""
        raise NotImplementedError

    def decode(self, states):
        """Image means (..., H, W, C) in the model's [-0.5, 0.5] scale."""
        return self.decoder(dists.features(states))

    def reward(self, states):
        """Predicted reward (mean) for each state, shape states' leading axes."""
        return self.reward_head((states["deter"], states["stoch"]))[..., 0]  # = features(states), unconcatenated

    def param_groups(self) -> dict[str, list[nnx.Module]]:
        """Named groups of submodules for the parameter table."""
        raise NotImplementedError


def segment_starts(is_first):
    """is_first with the first step forced True (nothing before a sequence is visible)."""
    return jnp.asarray(is_first, bool).at[:, 0].set(True)


def broadcast_context(context, batch: int):
    """Broadcast a batch-1 context to ``batch`` (cheap; used where the math needs equal batch axes)."""
    def bc(x):
        return jnp.broadcast_to(x, (batch,) + x.shape[1:]) if x.shape[0] != batch else x
    return jax.tree.map(bc, context)
