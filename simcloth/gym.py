"""Gymnasium adapters for the cloth-flattening env (optional: ``pip install "clothwm[gym]"``).

- :class:`ClothGymEnv` -- one cloth as a ``gymnasium.Env``.
- :class:`ClothVectorEnv` -- ``num_envs`` cloths in one batched simulator as a ``gymnasium.vector.VectorEnv``
  with next-step autoreset (``AutoresetMode.NEXT_STEP``).

Importing this module registers ``simcloth/ClothFlatten-v0`` (both entry points)::

    import gymnasium as gym
    import simcloth.gym  # noqa: F401  (registers the ids)

    env = gym.make("simcloth/ClothFlatten-v0", garment="towel", max_steps=20)
    envs = gym.make_vec("simcloth/ClothFlatten-v0", num_envs=8, vectorization_mode="vector_entry_point")

Observations are dicts of NumPy arrays: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres along the camera
axis (``render.far_depth`` where the ray hits nothing) and ``mask`` (H, W) uint8 in {0, 1}; the vector env adds a
leading env axis. An action is (pick u, pick v, place u, place v) in [-1, 1] normalised image coordinates (see
:mod:`simcloth.env`). The reward is the env's PlaNet-ClothPick reward; episodes never terminate and are truncated
after ``max_steps`` actions.
"""

from __future__ import annotations

from typing import Any, ClassVar

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        'simcloth.gym needs gymnasium>=1.0; install it with: pip install "clothwm[gym]"'
    ) from exc

import jax
import jax.numpy as jnp
import numpy as np

from simcloth.env import ClothEnv, EnvConfig, State, make_env

__all__ = ["ENV_ID", "ClothGymEnv", "ClothVectorEnv", "observation_space"]

ENV_ID = "simcloth/ClothFlatten-v0"

#: The scalar per-env entries of the step/reset ``info`` (from ``State.metrics`` and ``State.info``).
_METRIC_KEYS = ("nc", "ni", "iou", "coverage", "success", "keypoints_visible")
_INFO_KEYS = ("clipped", "grasped", "step")

_METADATA = {"render_modes": ["rgb_array"], "render_fps": 4}


def observation_space(cfg: EnvConfig) -> spaces.Dict:
    """The observation space of one env of ``cfg``."""
    h = cfg.image_size
    return spaces.Dict({
        "rgb": spaces.Box(0, 255, (h, h, 3), np.uint8),
        # depth never exceeds far_depth (the value of rays that hit nothing), so that is the bound
        "depth": spaces.Box(0.0, float(cfg.render.far_depth), (h, h), np.float32),
        "mask": spaces.Box(0, 1, (h, h), np.uint8),
    })


def _action_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (4,), np.float32)


def _build(garment: str | None, num_envs: int, init: str | None, config: EnvConfig | None,
           env_kwargs: dict[str, Any]) -> ClothEnv:
    if "num_envs" in env_kwargs:
        raise TypeError("num_envs is set by the adapter (ClothVectorEnv(num_envs=...)), not an env override")
    if config is None and garment is None:
        garment = "towel"
    return make_env(garment, num_envs=num_envs, init=init, config=config, **env_kwargs)


def _setup(obj, garment, num_envs, init, config, env_kwargs, max_steps, render_mode, render_size, supersample):
    """Checks and attributes both adapters share."""
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if render_mode is not None and render_mode not in obj.metadata["render_modes"]:
        raise ValueError(f"render_mode must be None or one of {obj.metadata['render_modes']}, got {render_mode!r}")
    obj.env = _build(garment, num_envs, init, config, env_kwargs)
    obj.max_steps = int(max_steps)
    obj.render_mode = render_mode
    obj.render_size = int(render_size)
    obj.render_supersample = int(supersample)


def _draw_seed(rng: np.random.Generator) -> int:
    """An episode's JAX seed, drawn from the env's gymnasium generator."""
    return int(rng.integers(0, 2**32, dtype=np.uint64))


def _keys(seeds) -> jax.Array:
    """(E,) typed JAX keys from E integer seeds (the single and the vector env share this, so they agree)."""
    return jax.vmap(jax.random.key)(jnp.asarray(np.asarray(seeds, np.uint32)))


def _check_options(options: dict[str, Any] | None, allowed: tuple[str, ...]) -> dict[str, Any]:
    options = {} if options is None else dict(options)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; supported: {list(allowed)}")
    return options


def _reset_needed() -> gymnasium.error.ResetNeeded:
    return gymnasium.error.ResetNeeded("call reset() before step() or render()")


class ClothGymEnv(gymnasium.Env):
    """One cloth of :func:`simcloth.make_env` as a Gymnasium env.

    Args:
        garment, init, config, **env_kwargs: passed to :func:`simcloth.make_env` (``num_envs`` is always 1),
            e.g. ``garment_params={"resolution": 32}``, ``image_size=64``, ``cloth={"substeps": 8}``.
        max_steps: actions per episode; ``step`` returns ``truncated=True`` on the ``max_steps``-th action.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` -> (render_size, render_size, 3) uint8, gripper drawn).
        render_size, render_supersample: resolution and colour rays per pixel side of ``render()``.

    ``reset(seed=s)`` seeds ``self.np_random`` and draws the episode's JAX key from it, so one seed gives one
    episode; ``options={"flat": True}`` starts flat (``False``: crumpled; absent: the config's ``init``).
    """

    metadata: ClassVar[dict[str, Any]] = dict(_METADATA)

    def __init__(self, garment: str | None = None, init: str | None = None, max_steps: int = 20,
                 render_mode: str | None = None, render_size: int = 256, render_supersample: int = 2,
                 config: EnvConfig | None = None, **env_kwargs: Any):
        _setup(self, garment, 1, init, config, env_kwargs, max_steps, render_mode, render_size, render_supersample)
        self.observation_space = observation_space(self.env.cfg)
        self.action_space = _action_space()
        self.state: State | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = _check_options(options, ("flat",))
        flat = None if options.get("flat") is None else jnp.array([bool(options["flat"])])
        self.state = self.env.reset(_keys([_draw_seed(self.np_random)]), flat)  # blocks until ready
        return self._obs(), self._info()

    def step(self, action):
        if self.state is None:
            raise _reset_needed()
        a = np.asarray(action, np.float32)
        if a.shape != (4,):
            raise ValueError(f"action must have shape (4,), got {a.shape}")
        self.state = self.env.step(self.state, a[None])  # NaN/Inf raise ValueError; blocks until ready
        info = self._info()
        reward = float(np.asarray(self.state.metrics["reward"])[0])
        return self._obs(), reward, False, info["step"] >= self.max_steps, info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self.state is None:
            raise _reset_needed()
        frames = self.env.render(self.state, size=self.render_size, supersample=self.render_supersample)
        return np.array(jax.block_until_ready(frames)[0], np.uint8)

    def close(self):
        self.state = None
        super().close()

    def _obs(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(self.state.obs[k])[0].copy() for k in ("rgb", "depth", "mask")}

    def _info(self) -> dict[str, Any]:
        s = self.state
        info: dict[str, Any] = {}
        for src, keys in ((s.metrics, _METRIC_KEYS), (s.info, _INFO_KEYS)):
            for k in keys:
                info[k] = np.asarray(src[k])[0].item()  # python float/int/bool
        return info


class ClothVectorEnv(VectorEnv):
    """``num_envs`` cloths in one batched :class:`~simcloth.env.ClothEnv` as a Gymnasium vector env.

    Same arguments as :class:`ClothGymEnv` plus ``num_envs``. Observations are batched dicts (leading env axis),
    actions have shape (num_envs, 4); rewards, terminations and truncations are (num_envs,) arrays and the info
    dict holds (num_envs,) arrays with Gymnasium's ``_key`` masks.

    Autoreset is next-step (``metadata["autoreset_mode"] = AutoresetMode.NEXT_STEP``): after an env returns
    ``truncated`` (``max_steps`` actions), the next ``step`` ignores that env's action and resets it, returning its
    first observation with reward 0 and ``terminated = truncated = False``; the other envs step as usual.

    ``reset(seed=s)`` seeds env i with ``s + i`` (or ``seed`` can be a list of per-env seeds), exactly as a
    ``SyncVectorEnv`` of :class:`ClothGymEnv` would, so env i here follows ``ClothGymEnv`` reset with ``s + i``.
    Options: ``"flat"`` (bool or (num_envs,) bools) and ``"reset_mask"`` ((num_envs,) bools: reset only those envs,
    the others keep their state; needs an earlier full reset).
    """

    metadata: ClassVar[dict[str, Any]] = {**_METADATA, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, garment: str | None = None, init: str | None = None, max_steps: int = 20,
                 render_mode: str | None = None, render_size: int = 256, render_supersample: int = 2,
                 config: EnvConfig | None = None, **env_kwargs: Any):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        _setup(self, garment, self.num_envs, init, config, env_kwargs, max_steps, render_mode, render_size,
               render_supersample)
        self.single_observation_space = observation_space(self.env.cfg)
        self.single_action_space = _action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.state: State | None = None
        self._env_rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, bool)
        self._merge = jax.jit(_merge_states)

    # --- gymnasium API -----------------------------------------------------------------------------------

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        e = self.num_envs
        options = _check_options(options, ("flat", "reset_mask"))
        mask = options.get("reset_mask")
        mask = np.ones(e, bool) if mask is None else np.asarray(mask)
        if mask.shape != (e,) or mask.dtype != np.bool_:
            raise ValueError(f"reset_mask must be a ({e},) bool array, got {mask.dtype} {mask.shape}")
        if not mask.all() and self.state is None:
            raise ValueError("a partial reset (reset_mask) needs an earlier full reset")
        if seed is None:
            seeds = [None] * e
        elif isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
            seeds = [int(seed) + i for i in range(e)]
        else:
            seeds = list(seed)
            if len(seeds) != e:
                raise ValueError(f"seed must be an int or {e} seeds, got {len(seeds)}")
        for i in np.flatnonzero(mask):
            if seeds[i] is not None or self._env_rngs[i] is None:
                self._env_rngs[i], _ = gymnasium.utils.seeding.np_random(seeds[i])
        self._reset_envs(mask, options.get("flat"))
        self._autoreset[mask] = False
        return self._obs(), self._infos()

    def step(self, actions):
        if self.state is None:
            raise _reset_needed()
        e = self.num_envs
        a = np.asarray(actions, np.float32)
        if a.shape != (e, 4):
            raise ValueError(f"actions must have shape ({e}, 4), got {a.shape}")
        reset = self._autoreset.copy()
        if not reset.all():
            # envs due for a reset ignore their action (zeros, so a NaN there cannot raise)
            self.state = self.env.step(self.state, np.where(reset[:, None], np.float32(0.0), a))
        if reset.any():
            self._reset_envs(reset, None)
        rewards = np.asarray(self.state.metrics["reward"]).astype(np.float64)
        rewards[reset] = 0.0  # already 0 in a fresh state; explicit for clarity
        steps = np.asarray(self.state.info["step"])
        terminations = np.zeros(e, bool)
        truncations = (steps >= self.max_steps) & ~reset
        self._autoreset = terminations | truncations
        return self._obs(), rewards, terminations, truncations, self._infos()

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self.state is None:
            raise _reset_needed()
        frames = self.env.render(self.state, size=self.render_size, supersample=self.render_supersample)
        frames = np.array(jax.block_until_ready(frames), np.uint8)
        return tuple(frames)

    def close_extras(self, **kwargs: Any) -> None:
        self.state = None

    # --- helpers --------------------------------------------------------------------------------------

    def _reset_envs(self, mask: np.ndarray, flat) -> None:
        """Reset the envs where ``mask``, each from its own generator; the others keep their state."""
        e = self.num_envs
        seeds = np.zeros(e, np.uint32)
        for i in np.flatnonzero(mask):
            seeds[i] = _draw_seed(self._env_rngs[i])
        if flat is None:
            flat_arr = None
        else:
            flat_arr = np.broadcast_to(np.asarray(flat, bool), (e,)).copy()
        fresh = self.env.reset(_keys(seeds), None if flat_arr is None else jnp.asarray(flat_arr))
        if mask.all() or self.state is None:
            self.state = fresh
        else:
            self.state = jax.block_until_ready(self._merge(jnp.asarray(mask), fresh, self.state))

    def _obs(self) -> dict[str, np.ndarray]:
        return {k: np.array(self.state.obs[k]) for k in ("rgb", "depth", "mask")}

    def _infos(self) -> dict[str, np.ndarray]:
        s = self.state
        infos: dict[str, np.ndarray] = {}
        for src, keys in ((s.metrics, _METRIC_KEYS), (s.info, _INFO_KEYS)):
            for k in keys:
                infos[k] = np.array(src[k])
                infos[f"_{k}"] = np.ones(self.num_envs, bool)
        return infos


def _merge_states(mask, new: State, old: State) -> State:
    """``new`` where ``mask`` (E,) else ``old``, leaf by leaf (every leaf has the env axis first)."""
    def pick(n, o):
        return jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)

    return jax.tree.map(pick, new, old)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point="simcloth.gym:ClothGymEnv",
                       vector_entry_point="simcloth.gym:ClothVectorEnv")
