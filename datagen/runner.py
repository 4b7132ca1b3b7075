"""Generate a dataset: pick this shard's segments, produce the missing ones in parallel, commit each whole.

The simulation itself is a pluggable *producer*: ``producer(cfg, segment_index)`` returns the arrays of the
episodes ``cfg.segment_range(segment_index)`` (leading axis = episodes; field list in docs/dataset.md). It
must be a pure function of ``(cfg, segment_index)`` — in particular independent of how many workers or
shards run — so that reruns, shards and Ray tasks all produce the same bytes. The default producer is
``datagen.episodes.produce_segment`` (simcloth episodes).

Backends: ``local`` runs segments in this process (workers=1; producing the next segment overlaps writing
the last one) or in ``workers`` spawned processes (Warp and JAX do not survive ``fork``); ``ray`` runs each segment as a Ray task against a path all nodes share.
Either way every segment is guarded by a per-segment file lock, so concurrent runs (even on several
machines) never write the same segment.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import multiprocessing
import os
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from clothwm.config import ConfigError, to_dict
from datagen import store
from datagen.config import POLICIES, DatagenConfig

Producer = Callable[[DatagenConfig, int], dict[str, np.ndarray]]
DEFAULT_PRODUCER = "datagen.episodes:produce_segment"
BACKENDS = ("local", "ray")


def resolve_producer(spec: str | Producer | None) -> Producer:
    """A producer from a callable, ``"package.module:function"``, or None (the simcloth producer, imported
    only now so that importing the runner stays light)."""
    if spec is None:
        spec = DEFAULT_PRODUCER
    if callable(spec):
        return spec
    module, sep, name = str(spec).partition(":")
    if not sep or not module or not name:
        raise ConfigError(f"producer: expected 'package.module:function', got {spec!r}")
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"producer: cannot import {spec!r} ({e})") from None
    if not callable(fn):
        raise ConfigError(f"producer: {spec!r} is not callable")
    return fn


def shard_segments(num_segments: int, shard_index: int = 0, num_shards: int = 1) -> list[int]:
    """Segments of shard ``shard_index`` of ``num_shards``: those with ``i % num_shards == shard_index``."""
    if num_shards < 1:
        raise ConfigError(f"num_shards: must be >= 1, got {num_shards}")
    if not 0 <= shard_index < num_shards:
        raise ConfigError(f"shard_index: must be in [0, {num_shards}), got {shard_index}")
    return list(range(shard_index, num_segments, num_shards))


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine the bytes, read from metadata (nothing heavy is imported)."""
    out = {}
    for dist in ("numpy", "zarr", "warp-lang", "mujoco", "jax", "clothwm"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def simulator_config(cfg: DatagenConfig) -> dict[str, Any]:
    """The simulator a dataset is made with, defaults resolved: simcloth's env config with ``cfg.sim`` applied
    (what every episode's env is built from, less garment kind, batch and start) and each garment kind's default
    parameters. Kept in the manifest and compared on resume, since a default changed in the installed simcloth
    would otherwise mix two simulators in one dataset without notice."""
    import simcloth
    from simcloth import garments

    env = to_dict(simcloth.env_config(cfg.garment_kinds[0], image_size=cfg.image_size, **cfg.sim))
    for key in ("garment", "num_envs", "init"):
        del env[key]
    resolved = {"env": env, "garment_defaults": {k: garments.default_params(k) for k in cfg.garment_kinds}}
    return json.loads(json.dumps(resolved, sort_keys=True))  # as sidecars store it: lists, sorted keys


def dataset_header(cfg: DatagenConfig) -> dict[str, Any]:
    """Everything about a dataset that is fixed by its config (the manifest minus segments)."""
    return {
        "config": to_dict(cfg),
        "simulator": simulator_config(cfg),
        "seed": cfg.seed,
        "policies": list(POLICIES),
        "garments": list(cfg.garment_kinds),
        "fields": store.field_schema(cfg.observations, cfg.image_size,
                                     None if cfg.store_particles else False),
        "versions": package_versions(),
    }


@dataclasses.dataclass(frozen=True)
class Summary:
    """Outcome of one ``generate`` call."""

    path: Path
    episodes: int  # committed episodes in the whole dataset
    target_episodes: int
    transitions: int  # committed transitions in the whole dataset
    segments: int  # committed segments in the whole dataset
    written: tuple[int, ...]  # segments this call produced
    skipped: tuple[int, ...]  # segments of this shard that were already committed
    episodes_written: int
    transitions_written: int
    bytes: int  # size on disk of the whole dataset
    seconds: float
    notes: tuple[str, ...] = ()  # repairs made while opening (leftovers removed, segments registered), GPU use

    @property
    def complete(self) -> bool:
        return self.episodes >= self.target_episodes

    @property
    def episodes_per_second(self) -> float:
        return self.episodes_written / self.seconds if self.seconds > 0 else 0.0

    @property
    def transitions_per_second(self) -> float:
        return self.transitions_written / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        """The one-line summary the CLI prints."""
        return (f"{self.path}: {self.episodes}/{self.target_episodes} episodes, {self.transitions} transitions, "
                f"{self.segments} segments, {self.bytes / 1e6:.1f} MB on disk; this run wrote "
                f"{len(self.written)} segments ({self.episodes_written} episodes) in {self.seconds:.1f} s = "
                f"{self.episodes_per_second:.2f} episodes/s, {self.transitions_per_second:.1f} transitions/s")


def _claim(root: Path, cfg: DatagenConfig, index: int, wait_for_lock: bool) -> tuple[str, store.FileLock | None]:
    """Take segment ``index``'s lock: ("claimed", lock) if it must be produced, else ("busy"|"skipped", None)."""
    lock = store.segment_lock(root, index, blocking=wait_for_lock)
    if not lock.acquire():
        return "busy", None
    try:
        have = store.committed_episodes(root, index)
        if have is not None and have >= len(cfg.segment_range(index)):
            side = store.read_sidecar(root / store.SEGMENTS / store.segment_name(index))
            store.commit_segment(root, index, side)  # idempotent; registers it after a kill
            lock.release()
            return "skipped", None
    except BaseException:
        lock.release()
        raise
    return "claimed", lock


def _store_claimed(root: Path, cfg: DatagenConfig, header: dict, index: int, raw: dict,
                   lock: store.FileLock) -> tuple[str, int, int]:
    """Check, write and register a produced segment, then release its lock."""
    try:
        episodes = cfg.segment_range(index)
        try:
            arrays, params = store.prepare_arrays(raw, header["fields"], len(episodes))
        except ValueError as e:
            raise ValueError(f"segment {index}: {e}") from None
        problems = store.value_problems(arrays, len(header["policies"]), len(header["garments"]))
        if problems:
            raise ValueError(f"segment {index}: producer output out of range: " + "; ".join(problems))
        dataset = {k: header[k] for k in ("config", "simulator", "seed", "policies", "garments", "fields")}
        side = store.write_segment(root, index, episodes.start, arrays, params, dataset=dataset,
                                   compression_level=cfg.compression_level)
        store.commit_segment(root, index, side)
        return "written", index, len(episodes)
    finally:
        lock.release()


def run_segment(root: str, cfg: DatagenConfig, producer: Producer, header: dict, index: int,
                wait_for_lock: bool) -> tuple[str, int, int]:
    """Produce and commit segment ``index`` unless it is committed or (without waiting) being written.

    Returns (status, index, episodes) with status "written", "skipped" or "busy". Runs in worker processes
    and Ray tasks, so everything it needs comes in as arguments.
    """
    status, lock = _claim(Path(root), cfg, index, wait_for_lock)
    if lock is None:
        return status, index, len(cfg.segment_range(index))
    try:
        raw = producer(cfg, index)
    except BaseException:
        lock.release()
        raise
    return _store_claimed(Path(root), cfg, header, index, raw, lock)


def _run_inline(todo: list[int], args: tuple, on_done: Callable[[tuple], str]) -> None:
    """One process, two stages: a writer thread compresses and stores segment i while the producer
    (a GPU simulator that mostly waits on the device) computes segment i + 1."""
    root, cfg, producer, header = args
    root = Path(root)
    queue = [(i, False) for i in todo]
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="datagen-writer") as writer:
        pending = None
        try:
            while queue:
                i, block = queue.pop(0)
                status, lock = _claim(root, cfg, i, block)
                if lock is None:
                    if on_done((status, i, len(cfg.segment_range(i)))) == "busy":
                        queue.append((i, True))  # another process holds it: wait for it after the rest
                    continue
                try:
                    raw = producer(cfg, i)
                    if pending is not None:  # at most one segment waits for the writer
                        previous, pending = pending, None
                        on_done(previous.result())
                except BaseException:
                    lock.release()
                    raise
                pending = writer.submit(_store_claimed, root, cfg, header, i, raw, lock)
            if pending is not None:
                on_done(pending.result())
                pending = None
        finally:
            if pending is not None:  # an error upstream: let the write in flight finish, then re-raise
                pending.exception()


class _Progress:
    """tqdm bar over episodes with a transitions/s readout; a no-op when disabled."""

    def __init__(self, total: int, steps: int, enabled: bool):
        self.steps, self.t0, self.bar = steps, time.perf_counter(), None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="ep", desc="datagen", dynamic_ncols=True, file=sys.stderr)

    def update(self, episodes: int) -> None:
        if self.bar is not None:
            self.bar.update(episodes)
            dt = max(time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix_str(f"{self.bar.n * self.steps / dt:.1f} transitions/s")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def local_gpus() -> list[str]:
    """The GPUs of this host that local workers are spread over: the entries of ``CUDA_VISIBLE_DEVICES`` if it is
    set, else the GPUs ``nvidia-smi -L`` lists (none without an NVIDIA driver). Asked without initialising CUDA,
    so the parent process holds no GPU memory that its workers need."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        ids = [d.strip() for d in visible.split(",")]
        return ids[: next((k for k, d in enumerate(ids) if not d or d.startswith("-")), len(ids))]  # CUDA stops there
    try:
        listed = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [str(k) for k in range(sum(line.startswith("GPU ") for line in listed.splitlines()))]


def _gpu_slots(workers: int, gpus: list[str]) -> list[tuple[str | None, bool]]:
    """(GPU, shared) for each worker: worker k gets ``gpus[k % len(gpus)]``; ``shared`` when it has company."""
    if not gpus:
        return [(None, False)] * workers
    mine = [gpus[k % len(gpus)] for k in range(workers)]
    return [(g, mine.count(g) > 1) for g in mine]


def _pin_worker(slots) -> None:
    """Process-pool initialiser: take a GPU slot before anything in this worker initialises CUDA. Workers sharing
    a GPU turn off XLA's preallocation (75 % of the card each would not fit twice) unless the user set it."""
    gpu, shared = slots.get()
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu
        if shared:
            os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def _run_local(todo: list[int], args: tuple, workers: int, on_done: Callable[[tuple], str],
               gpus: list[str]) -> None:
    if workers == 1:
        return _run_inline(todo, args, on_done)
    ctx = multiprocessing.get_context("spawn")
    slots = ctx.Queue()
    for slot in _gpu_slots(workers, gpus):
        slots.put(slot)
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_pin_worker,
                             initargs=(slots,)) as pool:
        try:
            futures = {pool.submit(run_segment, *args, i, False) for i in todo}
            while futures:
                done, futures = wait(futures, return_when=FIRST_COMPLETED)
                for f in done:
                    result = f.result()
                    if on_done(result) == "busy":
                        futures.add(pool.submit(run_segment, *args, result[1], True))
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _run_ray(todo: list[int], args: tuple, workers: int, on_done: Callable[[tuple], str],
             ray_options: dict | None, address: str | None) -> None:
    try:
        import ray
    except ImportError:
        raise ConfigError("backend: 'ray' needs the ray extra (pip install 'clothwm[ray]')") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address)  # None: RAY_ADDRESS if set, else a local instance
    try:
        # A task that asks for no GPU sees all of them and would simulate on the first, with every other task: on a
        # cluster with GPUs each segment takes one (Ray then sets CUDA_VISIBLE_DEVICES), as local workers do.
        gpu = {"num_gpus": 1} if ray.cluster_resources().get("GPU", 0) >= 1 else {}
        task = ray.remote(run_segment).options(**({"num_cpus": 1} | gpu | dict(ray_options or {})))
        limit = workers if workers > 1 else len(todo)
        queue = [(i, False) for i in todo]
        pending: dict[Any, int] = {}
        while queue or pending:
            while queue and len(pending) < limit:
                i, block = queue.pop(0)
                pending[task.remote(*args, i, block)] = i
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                result = ray.get(ref)
                if on_done(result) == "busy":
                    queue.append((result[1], True))
    finally:
        if started:
            ray.shutdown()


def generate(
    cfg: DatagenConfig,
    out: str | Path,
    *,
    producer: Producer | str | None = None,
    episodes: int | None = None,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    backend: str = "local",
    progress: bool = True,
    ray_options: dict | None = None,
    ray_address: str | None = None,
    gpus: list[str] | None = None,
) -> Summary:
    """Produce every missing segment of shard ``shard_index``/``num_shards`` of the dataset at ``out``.

    Committed segments are skipped, so rerunning the same command resumes; a crash loses at most the
    segments being written. ``episodes`` overrides ``cfg.episodes`` (an existing dataset may grow).
    ``backend="ray"``: segments become Ray tasks (``ray_options`` go to ``.options()``, e.g. ``num_gpus``);
    ``workers > 1`` then caps the tasks in flight; ``ray_address`` picks the cluster unless Ray is already
    initialised (then it is used as is, and left running). ``out`` must be visible to all Ray nodes.
    Local workers (``workers > 1``) are spread over ``gpus`` (CUDA device ids; default ``local_gpus()``, ``[]``
    pins nothing): worker k sees only ``gpus[k % len(gpus)]``. Ray places its tasks itself: one GPU each when the
    cluster has GPUs, unless ``ray_options`` say otherwise.
    """
    if episodes is not None:
        cfg = dataclasses.replace(cfg, episodes=episodes)
    if backend not in BACKENDS:
        raise ConfigError(f"backend: must be one of {list(BACKENDS)}, got {backend!r}")
    if workers < 1:
        raise ConfigError(f"workers: must be >= 1, got {workers}")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ConfigError("backend: 'ray' needs the ray extra (pip install 'clothwm[ray]')")
    segments = shard_segments(cfg.num_segments, shard_index, num_shards)
    producer = resolve_producer(producer)
    root = Path(out).resolve()
    header = dataset_header(cfg)
    t0 = time.perf_counter()
    _, notes = store.prepare_dataset(root, header)
    if backend == "local" and workers > 1:
        gpus = local_gpus() if gpus is None else list(gpus)
        if gpus:
            notes.append(f"{workers} workers over GPUs {','.join(gpus)} (worker k on GPU k mod {len(gpus)})")
    todo = [i for i in segments if (store.committed_episodes(root, i) or 0) < len(cfg.segment_range(i))]
    written: list[int] = []
    skipped: list[int] = sorted(set(segments) - set(todo))
    bar = _Progress(sum(len(cfg.segment_range(i)) for i in todo), cfg.episode_steps, progress)

    def on_done(result: tuple[str, int, int]) -> str:
        status, i, n = result
        if status == "written":
            written.append(i)
            bar.update(n)
        elif status == "skipped":
            skipped.append(i)
            bar.update(n)
        return status

    args = (str(root), cfg, producer, header)
    try:
        if backend == "ray":
            _run_ray(todo, args, workers, on_done, ray_options, ray_address)
        else:
            _run_local(todo, args, workers, on_done, gpus or [])
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    manifest = store.read_manifest(root)
    committed = sum(r["episodes"] for r in manifest["segments"].values())
    new = sum(len(cfg.segment_range(i)) for i in written)
    return Summary(
        path=root, episodes=committed, target_episodes=int(manifest["config"]["episodes"]),
        transitions=committed * cfg.episode_steps, segments=len(manifest["segments"]),
        written=tuple(sorted(written)), skipped=tuple(sorted(set(skipped))),
        episodes_written=new, transitions_written=new * cfg.episode_steps, bytes=store.dataset_bytes(root),
        seconds=seconds, notes=tuple(notes),
    )
