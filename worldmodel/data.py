"""Training data: episodes -> a step stream -> (episode, start) windows -> model batches.

Alignment. The dataset stores, per episode, observations o_0..o_{T-1}, ``action[t]`` (o_t -> o_{t+1}) and
``reward[t]`` (= r_{t+1}, earned by reaching o_{t+1}). The model wants ``actions[t]`` = the action that led INTO o_t
and ``rewards[t]`` = the reward of arriving at o_t, so both are shifted one step right inside each episode, with
zeros (and ``is_first = True``) at the episode's first observation:

    step in episode      0      1          2          ...  T-1
    images               o_0    o_1        o_2             o_{T-1}
    actions              0      action[0]  action[1]       action[T-2]
    rewards (masked at 0) 0      reward[0]  reward[1]       reward[T-2]
    is_first             True   False      False           False

Episodes are concatenated (in split order) into one stream of steps; a window of ``seq_len`` steps starts at any
step, so it may run on into the following episodes (PlaNet-ClothPick / the dissertation concatenate episodes the
same way); ``is_first`` marks where each new episode begins inside it.
"""

from __future__ import annotations

import queue
import threading

import jax
import jax.numpy as jnp
import numpy as np

from worldmodel.config import ACTION_DIM, FIELDS, ImageConfig


class DataError(ValueError):
    """Episode arrays are missing a field or have inconsistent shapes."""


def required_fields(image: ImageConfig) -> list[str]:
    names = list(dict.fromkeys(tuple(image.inputs) + tuple(image.outputs)))
    return names + ["action", "reward"]


def to_steps(episodes: dict[str, np.ndarray], image: ImageConfig) -> dict[str, np.ndarray]:
    """Flatten episode arrays (E, T, ...) into the model-aligned step stream (E * T, ...)."""
    for name in required_fields(image):
        if name not in episodes:
            raise DataError(f"episodes lack field {name!r} (have: {', '.join(sorted(episodes))})")
    obs_names = [n for n in required_fields(image) if n in FIELDS]
    per_step = [n for n in obs_names if not n.startswith("goal_")]
    ref = np.shape(episodes[per_step[0]] if per_step else episodes["reward"])
    E, T = ref[0], ref[1] + (0 if per_step else 1)
    action = np.asarray(episodes["action"], np.float32)
    steps: dict[str, np.ndarray] = {}
    for name in obs_names:
        x = np.asarray(episodes[name])
        if name.startswith("goal_"):  # one goal image per episode: repeat it at every step
            x = np.broadcast_to(x[:, None], (E, T) + x.shape[1:])
        if x.ndim == 4:
            x = x[..., None]
        want = (E, T, image.size, image.size, FIELDS[name][0])
        if x.shape != want:
            raise DataError(f"field {name!r}: expected shape {want}, got {x.shape}")
        steps[name] = x.reshape((E * T,) + x.shape[2:])
    reward = np.asarray(episodes["reward"], np.float32)
    if action.shape != (E, T - 1, ACTION_DIM):
        raise DataError(f"field 'action': expected shape {(E, T - 1, ACTION_DIM)}, got {action.shape}")
    if reward.shape != (E, T - 1):
        raise DataError(f"field 'reward': expected shape {(E, T - 1)}, got {reward.shape}")
    steps["actions"] = np.concatenate([np.zeros((E, 1, ACTION_DIM), np.float32), action], 1).reshape(E * T, -1)
    steps["rewards"] = np.concatenate([np.zeros((E, 1), np.float32), reward], 1).reshape(E * T)
    first = np.zeros((E, T), bool)
    first[:, 0] = True
    steps["is_first"] = first.reshape(E * T)
    return steps


def num_steps(steps) -> int:
    return int(steps["is_first"].shape[0])


def window_starts(key, n_steps: int, batch: int, seq_len: int):
    if n_steps < seq_len:
        raise DataError(f"the dataset has {n_steps} steps, fewer than data.seq_len = {seq_len}")
    return jax.random.randint(key, (batch,), 0, n_steps - seq_len + 1)


def gather_windows(steps, starts, seq_len: int):
    """Windows (B, L, ...) of the step stream beginning at ``starts`` (works on NumPy and JAX arrays)."""
    xp = jnp if isinstance(starts, jax.Array) else np
    idx = starts[:, None] + xp.arange(seq_len)[None, :]
    return {k: v[idx] for k, v in steps.items()}


def sample_windows(steps, key, batch: int, seq_len: int):
    """Uniformly drawn windows; jit-friendly (``steps`` may live on the device)."""
    return gather_windows(steps, window_starts(key, num_steps(steps), batch, seq_len), seq_len)


def _to_float(x, name: str, image: ImageConfig):
    kind = FIELDS[name][1]
    x = x.astype(jnp.float32)
    if kind == "uint8":
        return x / 255.0 - 0.5
    if kind == "binary":
        return x - 0.5
    lo, hi = image.depth_range
    return jnp.clip((x - lo) / (hi - lo), 0.0, 1.0) - 0.5


def stack_images(fields, names, image: ImageConfig):
    """uint8/float fields (rgb (..., H, W, 3), depth/mask (..., H, W, 1)) -> the model's float stack in [-0.5, 0.5].

    Accepts depth and mask with or without their trailing channel axis (env observations have none).
    """
    def one(n):
        x = jnp.asarray(fields[n])
        if FIELDS[n][0] == 1 and x.shape[-1] != 1:
            x = x[..., None]
        return _to_float(x, n, image)
    return jnp.concatenate([one(n) for n in names], -1)


def to_batch(window, image: ImageConfig):
    """Raw window -> model batch: float32 images in [-0.5, 0.5] stacked per ``image.inputs`` / ``outputs``."""
    stack = lambda names: jnp.concatenate([_to_float(window[n], n, image) for n in names], -1)  # noqa: E731
    return {
        "images": stack(image.inputs),
        "targets": stack(image.outputs),
        "actions": jnp.asarray(window["actions"], jnp.float32),
        "rewards": jnp.asarray(window["rewards"], jnp.float32),
        "is_first": jnp.asarray(window["is_first"], bool),
    }


def transform(batch, code):
    """Apply dihedral symmetry ``code`` (B,) in 0..7 to images and actions of each window.

    Bit 0 transposes (swap rows/columns, x <-> y), bit 1 flips rows (y -> -y), bit 2 flips columns (x -> -x).
    Actions are (pick x, pick y, place x, place y) with x = column, y = row; pixel centres map exactly.
    """
    code = jnp.asarray(code)

    def per_image(img, c):  # img (L, H, W, C)
        img = jnp.where(c & 1, jnp.swapaxes(img, 1, 2), img)
        img = jnp.where(c & 2, img[:, ::-1], img)
        return jnp.where(c & 4, img[:, :, ::-1], img)

    def per_action(a, c):  # a (L, 4)
        xy = a.reshape(a.shape[0], 2, 2)
        xy = jnp.where(c & 1, xy[..., ::-1], xy)
        xy = xy * jnp.where(c & 2, jnp.array([1.0, -1.0]), 1.0)
        xy = xy * jnp.where(c & 4, jnp.array([-1.0, 1.0]), 1.0)
        return xy.reshape(a.shape)

    out = dict(batch)
    out["images"] = jax.vmap(per_image)(batch["images"], code)
    out["targets"] = jax.vmap(per_image)(batch["targets"], code)
    out["actions"] = jax.vmap(per_action)(batch["actions"], code)
    return out


def augment(batch, key):
    """Random trajectory-level rotation/flip (one of the 8 symmetries of the square) per window."""
    if batch["images"].shape[-3] != batch["images"].shape[-2]:
        raise DataError("augmentation needs square images")
    return transform(batch, jax.random.randint(key, (batch["images"].shape[0],), 0, 8))


class HostStream:
    """Windows sampled on the host from a step stream too large for the device, with a prefetch thread.

    ``steps`` is a dict of NumPy-like arrays (NumPy, or lazily read arrays); windows for step ``i`` depend only
    on (seed, i), so a restarted run sees the same data.
    """

    def __init__(self, steps, batch: int, seq_len: int, seed: int, start: int, prefetch: int = 2):
        self.steps, self.batch, self.seq_len, self.seed = steps, batch, seq_len, seed
        self.n = num_steps(steps)
        if self.n < seq_len:
            raise DataError(f"the dataset has {self.n} steps, fewer than data.seq_len = {seq_len}")
        self._q: queue.Queue = queue.Queue(maxsize=prefetch)
        self._stop = threading.Event()
        self._next = start
        self._thread = threading.Thread(target=self._fill, daemon=True)
        self._thread.start()

    def window(self, i: int):
        rng = np.random.default_rng((self.seed, i))
        starts = rng.integers(0, self.n - self.seq_len + 1, self.batch)
        return gather_windows(self.steps, starts, self.seq_len)

    def _fill(self):
        i = self._next
        while not self._stop.is_set():
            try:
                item = (i, self.window(i))
            except Exception as e:  # surfaced in get()
                item = (i, e)
            while not self._stop.is_set():
                try:
                    self._q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            i += 1

    def get(self, i: int):
        j, item = self._q.get()
        if j != i:
            raise RuntimeError(f"host stream out of order: wanted step {i}, got {j}")
        if isinstance(item, Exception):
            raise item
        return item

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)


def load_dataset(path, split: str, image: ImageConfig) -> dict[str, np.ndarray]:
    """Episodes of one split (``train``, ``val``, ``eval``, or ``all``) of a datagen dataset, as NumPy arrays."""
    from datagen.store import open_dataset  # the one package of ours that worldmodel may use

    ds = open_dataset(path)
    idx = np.arange(ds.num_episodes) if split == "all" else np.asarray(ds.split(split))
    if idx.size == 0:
        raise DataError(f"{path}: split {split!r} has no episodes")
    return ds.load(fields=required_fields(image), episodes=idx)
