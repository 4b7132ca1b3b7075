"""Offline training: one jitted pure update step and the loop around it.

The step is a pure function ``(TrainState, data, key) -> (TrainState, metrics)``: the model is rebuilt from its
graph definition and parameters inside (``nnx.merge``), so nothing outside the arguments changes. When the
dataset fits in device memory, windows are sampled inside the step; otherwise a host thread samples them, from the
split in host memory or, when it does not fit there either, read lazily from the zarr store (``data.stream``).

Randomness: the key of update i is ``fold_in(key(seed), i)`` and host-sampled windows depend only on (seed, i),
so a run restarted from its last checkpoint finishes with the same parameters as one never interrupted (CPU).

A non-finite loss or gradient norm leaves parameters and optimiser state untouched; the update is counted as
skipped, and ``train.max_nonfinite`` skips in a row stop training with :class:`TrainingError`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import yaml
from flax import nnx

from worldmodel import checkpoint as ckpt
from worldmodel import data as wdata
from worldmodel import parallel
from worldmodel.config import ConfigError, OptimConfig, WorldModelConfig, to_dict
from worldmodel.losses import world_model_loss
from worldmodel.models import build_model


class TrainingError(RuntimeError):
    """Training cannot go on (too many non-finite updates in a row, or a run that does not match its config)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: jax.Array  # batches processed, skipped ones included
    skipped: jax.Array  # updates skipped for non-finite loss / gradients
    streak: jax.Array  # skipped in a row

    def as_dict(self):
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def schedule(cfg: OptimConfig):
    """Learning rate per applied update: constant, or linear from lr to lr_end over decay_steps, then flat."""
    if cfg.lr_end is None:
        return optax.constant_schedule(cfg.lr)
    return optax.linear_schedule(cfg.lr, cfg.lr_end, cfg.decay_steps)


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    lr = schedule(cfg)
    if cfg.name == "adam":
        opt = optax.adam(lr, eps=cfg.eps)
    else:
        opt = optax.adamw(lr, eps=cfg.eps, weight_decay=cfg.weight_decay)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), opt) if cfg.grad_clip > 0 else opt


def init_state(cfg: WorldModelConfig):
    """(graphdef, optimiser, initial TrainState) for ``cfg``; parameters drawn from ``train.seed``."""
    model = build_model(cfg.model, cfg.train.seed)
    graphdef, params = nnx.split(model, nnx.Param)
    tx = make_optimizer(cfg.optim)
    zero = lambda: jnp.zeros((), jnp.int32)  # noqa: E731  (distinct buffers: the step donates its state)
    return graphdef, tx, TrainState(params, tx.init(params), zero(), zero(), zero())


_STEPS: dict = {}


def make_step(graphdef, tx, cfg: WorldModelConfig, mesh=None):
    """Jitted ``(state, window, key)`` and ``(state, steps, key)`` (windows sampled inside) update steps.

    Cached per (model, loss, optim, data config, devices): a resumed run in the same process reuses the
    compiled step.
    """
    d = cfg.data
    cache_key = (cfg.model, cfg.loss, cfg.optim, d.batch, d.seq_len, d.augment,
                 None if mesh is None else tuple(mesh.devices.flat))
    if cache_key not in _STEPS:
        _STEPS[cache_key] = _make_step(graphdef, tx, cfg, mesh)
    return _STEPS[cache_key]


def _make_step(graphdef, tx, cfg: WorldModelConfig, mesh):
    lr_at = schedule(cfg.optim)

    def update(state: TrainState, window, key):
        k_aug, k_loss = jax.random.split(key)
        batch = wdata.to_batch(window, cfg.model.image)
        if cfg.data.augment:
            batch = wdata.augment(batch, k_aug)

        def loss_fn(params):
            model = nnx.merge(graphdef, params)
            return world_model_loss(model, batch, k_loss, state.step, cfg.model, cfg.loss)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        gnorm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        pick = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)  # noqa: E731
        new = TrainState(
            params=pick(params, state.params),
            opt_state=pick(opt_state, state.opt_state),
            step=state.step + 1,
            skipped=state.skipped + (~finite).astype(jnp.int32),
            streak=jnp.where(finite, 0, state.streak + 1),
        )
        metrics = dict(metrics, grad_norm=gnorm, finite=finite, streak=new.streak, skipped=new.skipped,
                       lr=lr_at(state.step - state.skipped))
        return new, metrics

    def sampled(state: TrainState, steps, key):
        k_data, k = jax.random.split(key)
        window = wdata.sample_windows(steps, k_data, cfg.data.batch, cfg.data.seq_len)
        if mesh is not None:
            window = jax.lax.with_sharding_constraint(window, parallel.batch_sharding(mesh))
        return update(state, window, k)

    return jax.jit(update, donate_argnums=0), jax.jit(sampled, donate_argnums=0)


def step_key(seed: int, i: int):
    return jax.random.fold_in(jax.random.key(seed), i)


def _fits_on_device(steps, fraction: float) -> bool:
    stats = jax.devices()[0].memory_stats() or {}
    limit = stats.get("bytes_limit")
    if limit is None:  # CPU: host memory is device memory
        return True
    return sum(np.asarray(v).nbytes for v in steps.values()) < fraction * limit


def host_memory_bytes() -> int:
    """Physical memory, or the cgroup limit when lower (containers and batch schedulers enforce that one)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for limit in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            value = Path(limit).read_text().strip()
        except OSError:
            continue
        if value.isdigit():
            total = min(total, int(value))
    return total


def _load_into_memory(d, nbytes: int) -> bool:
    """Whether a lazily opened split is loaded whole (``data.stream``; 'auto' asks whether it fits the host)."""
    if d.stream == "auto":
        return d.in_memory == "always" or nbytes < d.host_fraction * host_memory_bytes()
    return d.stream == "memory"


# Data keys that change how the windows are read, never which windows a run sees: a resumed run may change them.
_READ_ONLY_KEYS = ("prefetch", "stream", "host_fraction")


def _check_resume(run: Path, cfg: WorldModelConfig):
    saved = run / "config.yaml"
    if not saved.exists():
        return
    old = yaml.safe_load(saved.read_text())
    new = to_dict(cfg)
    for tree in (old, new):
        if isinstance(tree.get("data"), dict):
            tree["data"] = {k: v for k, v in tree["data"].items() if k not in _READ_ONLY_KEYS}
    for section in ("model", "loss", "optim", "data"):
        if old.get(section) != new[section]:
            raise TrainingError(f"{run}: existing run was trained with a different '{section}' config; "
                                "use a new --out directory")
    if old.get("train", {}).get("seed") != cfg.train.seed:
        raise TrainingError(f"{run}: existing run used train.seed = {old['train'].get('seed')}")


class MetricsLog:
    """metrics.jsonl (one object per logged step), optionally mirrored to TensorBoard.

    Each line also has ``updates_per_s`` over the interval since the previous line (the first interval of a
    process includes compilation).
    """

    def __init__(self, run: Path, resume_step: int, tensorboard: bool):
        self.path = run / "metrics.jsonl"
        if self.path.exists():  # drop lines past the checkpoint we resume from
            keep = [ln for ln in self.path.read_text().splitlines()
                    if ln.strip() and json.loads(ln)["step"] <= resume_step]
            self.path.write_text("".join(ln + "\n" for ln in keep))
        self.last = (resume_step, time.perf_counter())
        self.tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError as e:
                raise TrainingError("train.tensorboard needs the 'tensorboard' extra (tensorboardX)") from e
            self.tb = SummaryWriter(str(run / "tb"))

    def write(self, step: int, metrics: dict):
        now = time.perf_counter()
        rate = (step - self.last[0]) / max(now - self.last[1], 1e-9)
        self.last = (step, now)
        rec = {"step": step, **{k: float(v) for k, v in metrics.items()}, "updates_per_s": rate}
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")
        if self.tb is not None:
            for k, v in rec.items():
                if k != "step":
                    self.tb.add_scalar(k, v, step)

    def close(self):
        if self.tb is not None:
            self.tb.close()


def train(cfg: WorldModelConfig, episodes, out, steps: int | None = None, progress: bool = True):
    """Train on ``episodes`` into run directory ``out``; resumes if it has checkpoints. Returns the final TrainState.

    ``episodes`` is a dict of arrays (E, T, ...) or a :class:`worldmodel.data.LazySteps`, which is loaded whole
    or read per window as ``data.stream`` says.
    """
    from tqdm import tqdm

    total = cfg.train.steps if steps is None else steps
    if steps is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps))
    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    mesh = parallel.make_mesh()
    graphdef, tx, state = init_state(cfg)
    mgr = ckpt.manager(run, cfg.train.keep)
    start = 0
    if mgr.latest_step() is not None:
        _check_resume(run, cfg)
        start, restored = ckpt.restore(mgr, state.as_dict())
        state = TrainState(**restored)
    (run / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    state = parallel.replicate(state, mesh)
    update, sampled = make_step(graphdef, tx, cfg, mesh)
    if isinstance(episodes, wdata.LazySteps):
        if episodes.image != cfg.model.image:
            raise wdata.DataError("the lazy step stream was opened for another model.image config")
        if _load_into_memory(cfg.data, episodes.nbytes):
            episodes = episodes.load()
    if isinstance(episodes, wdata.LazySteps):  # still lazy: sampled on the host, window by window
        stream_steps, on_device = episodes, False
    else:
        stream_steps = wdata.to_steps(episodes, cfg.model.image)
        on_device = cfg.data.in_memory == "always" or (
            cfg.data.in_memory == "auto" and _fits_on_device(stream_steps, cfg.data.device_fraction))
    if not on_device and cfg.data.batch % mesh.size:  # in device memory XLA pads an uneven split itself
        raise ConfigError(f"data.batch: {cfg.data.batch} is not divisible by the {mesh.size} devices, which a "
                          "dataset streamed from the host needs (one that fits in device memory does not)")
    stream = None
    if on_device:
        dev_steps = parallel.replicate_host(stream_steps, mesh)
    else:
        stream = wdata.HostStream(stream_steps, cfg.data.batch, cfg.data.seq_len, cfg.train.seed, start,
                                  cfg.data.prefetch)
    log = MetricsLog(run, start, cfg.train.tensorboard)
    bar = tqdm(total=total, initial=start, disable=not progress, unit="upd", dynamic_ncols=True)
    pending = None  # metrics of the previous update, read one step late to keep the device busy
    t0 = time.perf_counter()
    try:
        for i in range(start, total):
            key = step_key(cfg.train.seed, i)
            if on_device:
                state, metrics = sampled(state, dev_steps, key)
            else:
                window = parallel.shard_batch(stream.get(i), mesh)
                state, metrics = update(state, window, key)
            if pending is not None:
                _after(pending, cfg, log, bar)
            pending = (i + 1, metrics)
            done = i + 1
            if done % cfg.train.ckpt_every == 0 or done == total:
                _after(pending, cfg, log, bar)
                pending = None
                ckpt.save(mgr, done, jax.device_get(state.as_dict()), cfg)
        if pending is not None:
            _after(pending, cfg, log, bar)
    finally:
        bar.close()
        log.close()
        if stream is not None:
            stream.close()
    elapsed = time.perf_counter() - t0
    if progress and total > start:
        print(f"trained {total - start} updates in {elapsed:.1f} s; {int(state.skipped)} skipped")
    return state


def _after(pending, cfg: WorldModelConfig, log: MetricsLog, bar):
    done, metrics = pending
    streak = int(metrics["streak"])
    if streak >= cfg.train.max_nonfinite:
        raise TrainingError(f"update {done}: {streak} non-finite losses/gradients in a row "
                            f"(train.max_nonfinite = {cfg.train.max_nonfinite}); stopping. "
                            "The last checkpoint holds the last finite parameters.")
    bar.update(1)
    if done % cfg.train.log_every == 0:
        m = jax.device_get(metrics)
        log.write(done, m)
        bar.set_postfix(loss=f"{float(m['loss']):.3g}", img=f"{float(m['image_loss']):.3g}",
                        rew=f"{float(m['reward_loss']):.3g}", kl=f"{float(m['kl']):.3g}", refresh=False)
