"""Agents: ``reset(obs)`` at an episode start, ``act(obs, key) -> (actions (E, 4), info)`` every step.

``obs`` is the env's batched observation dict (rgb, depth, mask) plus ``state``, the simcloth State, which only
the privileged scripted agents read. Agents act for all envs of a batch at once.
"""

from __future__ import annotations

from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from planners.cem import CEMConfig
from planners.mpc import History, WorldModelPlanner, load_planner_model
from simcloth import policies


class Agent(Protocol):
    name: str

    def reset(self, obs) -> None: ...

    def act(self, obs, key) -> tuple[np.ndarray, dict]: ...


def _env_rngs(key, n: int) -> list[np.random.Generator]:
    """One NumPy generator per env from a JAX key (so a scripted agent's choices follow the key)."""
    seed = np.asarray(jax.random.key_data(key)).ravel().tolist()
    return [np.random.default_rng(seed + [e]) for e in range(n)]


class ScriptedAgent:
    """A simcloth per-env policy (random, random-on-mask) as an agent."""

    def __init__(self, name: str, env, policy):
        self.name, self.env, self.policy = name, env, policy

    def reset(self, obs) -> None:
        pass

    def act(self, obs, key):
        state = obs["state"]
        rngs = _env_rngs(key, self.env.num_envs)
        return np.stack([self.policy(self.env, state, e, rngs[e]) for e in range(self.env.num_envs)]), {}


class OracleAgent:
    """The privileged flattening expert, ``policies.flatten_action`` (an upper reference; reads particles)."""

    name = "oracle"

    def __init__(self, env):
        self.env = env

    def reset(self, obs) -> None:
        pass

    def act(self, obs, key):
        return np.asarray(policies.flatten_action(self.env, obs["state"]), np.float32), {}


class MPCAgent:
    """CEM-MPC through a world model loaded from a checkpoint alone; keeps the latent history across steps."""

    def __init__(self, name: str, checkpoint, cem_cfg: CEMConfig, image_size: int, window: int,
                 precision: dict | None = None):
        model, cfg, step = load_planner_model(checkpoint, image_size, precision)
        self._setup(name, model, cfg, cem_cfg, window)
        self.checkpoint, self.step = str(checkpoint), step

    @classmethod
    def from_model(cls, name: str, model, model_cfg, cem_cfg: CEMConfig, window: int) -> MPCAgent:
        """An agent around an in-memory model (benchmarks, notebooks); no checkpoint involved."""
        agent = cls.__new__(cls)
        agent._setup(name, model, model_cfg, cem_cfg, window)
        agent.checkpoint, agent.step = None, None
        return agent

    def _setup(self, name, model, cfg, cem_cfg, window):
        self.name = name
        self.kind = cfg.model.kind
        self.compute_dtype = cfg.model.compute_dtype
        self.activation_dtype = cfg.model.activation_dtype
        self.planner = WorldModelPlanner(model, cfg, cem_cfg, window)
        self.history = History(window)
        self.cem_cfg = cem_cfg
        self._last = None
        self._plans = None

    def reset(self, obs) -> None:
        self.history.reset(self.planner.images(obs))
        self._last = None
        self._plans = None

    def condition(self, images, actions) -> None:
        """Replace the history with given observations (T, E, ...) model floats and actions (T, E, 4) into them."""
        self.history.images = list(images)
        self.history.actions = [np.asarray(a, np.float32) for a in actions]
        self._last = None

    def act(self, obs, key):
        if self._last is not None:  # the observation the last action led to
            self.history.append(self._last, self.planner.images(obs))
        img, act, first = self.history.arrays()
        means = None
        if self.cem_cfg.warm_start and self._plans is not None:
            means = jnp.concatenate([self._plans[:, 1:], jnp.zeros_like(self._plans[:, :1])], 1)
        plan = self.planner.plan(img, act, first, jnp.asarray(obs["mask"]), key, means)
        self._last, self._plans = plan.actions, jnp.asarray(plan.plans)
        return plan.actions, {"imagined": plan.imagined, "predicted_reward": plan.predicted_reward,
                              "valid": plan.valid}


SCRIPTED = {
    "random": policies.random_action,
    "random_on_mask": policies.random_on_mask_action,
}


def check_spec(spec: str) -> str:
    """The agent's name; ValueError for a spec that names no agent (checked before any simulation)."""
    if "=" in spec:
        name, path = spec.split("=", 1)
        if not name or not path or not name.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"agent {spec!r}: expected NAME=CHECKPOINT with NAME of letters, digits, - or _")
        return name
    if spec not in (*SCRIPTED, "oracle"):
        raise ValueError(f"unknown agent {spec!r} (known: {', '.join([*SCRIPTED, 'oracle'])}, or NAME=CHECKPOINT)")
    return spec


def make_agent(spec: str, env, cem_cfg: CEMConfig, window: int, precision: dict | None = None) -> Agent:
    """``random`` | ``random_on_mask`` | ``oracle`` | ``NAME=CHECKPOINT`` (an RSSM or TSSM run directory);
    ``precision`` overrides the MPC agents' ``compute_dtype`` / ``activation_dtype`` (EvalConfig.precision)."""
    name = check_spec(spec)
    if "=" in spec:
        return MPCAgent(name, spec.split("=", 1)[1], cem_cfg, env.cfg.image_size, window, precision)
    if spec == "oracle":
        return OracleAgent(env)
    return ScriptedAgent(spec, env, SCRIPTED[spec])
