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

The stream exists in two forms with identical windows: a dict of NumPy arrays (:func:`to_steps`, the whole split in
memory) and :class:`LazySteps` (episodes read from the zarr store only when a window touches them).
"""

from __future__ import annotations

import collections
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
    if isinstance(steps, LazySteps):
        return steps.num_steps
    return int(steps["is_first"].shape[0])


def window_starts(key, n_steps: int, batch: int, seq_len: int):
    if n_steps < seq_len:
        raise DataError(f"the dataset has {n_steps} steps, fewer than data.seq_len = {seq_len}")
    return jax.random.randint(key, (batch,), 0, n_steps - seq_len + 1)


def gather_windows(steps, starts, seq_len: int):
    """Windows (B, L, ...) of the step stream beginning at ``starts`` (NumPy or JAX arrays, or :class:`LazySteps`)."""
    if isinstance(steps, LazySteps):
        return steps.gather(starts, seq_len)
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

    ``steps`` is a dict of NumPy arrays or a :class:`LazySteps`; windows for step ``i`` depend only on (seed, i),
    so a restarted run sees the same data whichever form the stream takes.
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


def _open_split(path, split: str):
    """(dataset, positions of the split's episodes in it, in split order)."""
    from datagen.store import open_dataset  # the one package of ours that worldmodel may use

    ds = open_dataset(path)
    idx = np.asarray(ds.split(split))
    if idx.size == 0:
        raise DataError(f"{path}: split {split!r} has no episodes")
    return ds, idx


def load_dataset(path, split: str, image: ImageConfig) -> dict[str, np.ndarray]:
    """Episodes of one split (``train``, ``val``, ``eval``, or ``all``) of a datagen dataset, as NumPy arrays."""
    ds, idx = _open_split(path, split)
    return ds.load(fields=required_fields(image), episodes=idx)


class LazySteps:
    """The step stream of a dataset split, read from the zarr store one episode (= one chunk) at a time.

    For splits larger than host memory: opening reads only the manifest and the episode seeds (to find the
    split), and :meth:`gather` decodes just the episodes its windows touch, through :func:`to_steps` on each
    episode, so windows equal ``gather_windows(to_steps(load_dataset(...)), starts, L)`` bit for bit. The last
    ``cache`` decoded episodes are kept so that episodes recurring in nearby batches are not decoded again; the
    cache is guarded by a lock because the prefetch thread reads through it.
    """

    def __init__(self, path, split: str, image: ImageConfig, cache: int = 64):
        self.path, self.split, self.image = path, split, image
        self.ds, self.idx = _open_split(path, split)
        self.fields = required_fields(image)
        missing = [f for f in self.fields if f not in self.ds.fields]
        if missing:
            have = ", ".join(sorted(self.ds.fields))
            raise DataError(f"{path}: the dataset lacks field {missing[0]!r} (have: {have})")
        self.T = int(self.ds.fields["reward"]["shape"][0]) + 1  # observations per episode
        self.num_steps = len(self.idx) * self.T
        self._cache: collections.OrderedDict[int, dict] = collections.OrderedDict()
        self._size = cache
        self._lock = threading.Lock()
        self._episode(0)  # fail now, not in the prefetch thread, if shapes do not fit ``image``

    @property
    def nbytes(self) -> int:
        """Bytes of the whole stream in memory (what ``to_steps`` would allocate), from the schema alone."""
        pixels = self.image.size ** 2
        per_step = sum(pixels * FIELDS[n][0] * np.dtype(self.ds.fields[n]["dtype"]).itemsize
                       for n in self.fields if n in FIELDS)
        per_step += ACTION_DIM * 4 + 4 + 1  # actions, rewards (float32), is_first (bool)
        return self.num_steps * per_step

    def load(self) -> dict[str, np.ndarray]:
        """The whole split as episode arrays (E, T, ...), as :func:`load_dataset` returns it."""
        return self.ds.load(fields=self.fields, episodes=self.idx)

    def _episode(self, e: int) -> dict[str, np.ndarray]:
        """Step arrays (T, ...) of the split's ``e``-th episode."""
        with self._lock:
            if e in self._cache:
                self._cache.move_to_end(e)
                return self._cache[e]
        pos = int(self.idx[e])
        steps = to_steps({f: self.ds.read(f, pos)[None] for f in self.fields}, self.image)
        with self._lock:
            self._cache[e] = steps
            while len(self._cache) > self._size:
                self._cache.popitem(last=False)
        return steps

    def gather(self, starts, seq_len: int) -> dict[str, np.ndarray]:
        """Windows (B, L, ...) beginning at stream positions ``starts``; see :func:`gather_windows`."""
        pos = np.asarray(starts)[:, None] + np.arange(seq_len)[None, :]
        if pos.size and (pos.min() < 0 or pos.max() >= self.num_steps):
            raise IndexError(f"windows run outside the {self.num_steps}-step stream")
        ep, t = np.divmod(pos, self.T)
        out: dict[str, np.ndarray] = {}
        for e in np.unique(ep):
            steps = self._episode(int(e))
            sel = ep == e
            for k, v in steps.items():
                if k not in out:
                    out[k] = np.empty(pos.shape + v.shape[1:], v.dtype)
                out[k][sel] = v[t[sel]]
        return out
