"""The on-disk dataset: segment writer, manifest, checksums and the reader.

Layout, fields and the observation/action alignment are specified once in ``docs/dataset.md``. In short::

    DATASET/
      manifest.json              format version, config, resolved simulator, seed, versions, fields, segments
      .manifest.lock             fcntl lock serialising manifest read-modify-write
      segments/seg-000000.zarr/  one zarr v3 group per segment, written once; _segment.json is its sidecar
      segments/.tmp-*/           segments being written (invisible to readers, removed after a crash)

This module imports only numpy, zarr and the standard library: the world models read datasets through it and
must not pull in the simulator.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import json
import math
import os
import re
import shutil
import uuid
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
MANIFEST_LOCK = ".manifest.lock"
SEGMENTS = "segments"
SIDECAR = "_segment.json"
_SEG_RE = re.compile(r"seg-(\d{6,})\.zarr")
_TEMP_RE = re.compile(r"\.(?:tmp|old)-(\d{6,})-[0-9a-f]{32}")
_LOCK_RE = re.compile(r"\.lock-(\d{6,})")
_BLOCK = 1 << 20


# --- errors ---------------------------------------------------------------------------------------------


class DatasetError(Exception):
    """A dataset cannot be opened, read or extended as asked."""


class MissingSegmentError(DatasetError):
    """The manifest lists a segment whose folder is gone."""


class CorruptSegmentError(DatasetError):
    """A committed segment's files do not match its checksum, sizes, schema or value ranges."""


class FormatVersionError(DatasetError):
    """The dataset was written in a format version this code does not read."""


# --- schema ---------------------------------------------------------------------------------------------

# name -> (shape in terms of T, H, W, N, dtype). Per episode; stored arrays get a leading episode axis.
_FIELDS: dict[str, tuple[tuple[str | int, ...], str]] = {
    "rgb": (("T", "H", "W", 3), "uint8"),
    "depth": (("T", "H", "W"), "float32"),
    "mask": (("T", "H", "W"), "uint8"),
    "goal_rgb": (("H", "W", 3), "uint8"),
    "goal_mask": (("H", "W"), "uint8"),
    "action": (("T-1", 4), "float32"),
    "reward": (("T-1",), "float32"),
    "nc": (("T",), "float32"),
    "coverage": (("T",), "float32"),
    "ni": (("T",), "float32"),
    "success": (("T",), "bool"),
    "terminal": (("T",), "bool"),
    "policy": (("T-1",), "int8"),
    "garment": ((), "int8"),
    "seed": ((), "int64"),
}
_PARTICLES = (("T", "N", 3), "float32")


def field_schema(observations: int, image_size: int, particles: int | None | bool = False) -> dict[str, dict]:
    """Per-episode ``{"shape": [...], "dtype": str}`` of every stored array field.

    ``particles``: False = not stored; None = stored, count not known yet (JSON null); int = particle count.
    """
    dims = {"T": observations, "T-1": observations - 1, "H": image_size, "W": image_size}
    spec = dict(_FIELDS)
    if particles is not False:
        spec["particles"] = _PARTICLES
        dims["N"] = particles  # type: ignore[assignment]
    return {
        name: {"shape": [dims[d] if isinstance(d, str) else d for d in shape], "dtype": dtype}
        for name, (shape, dtype) in spec.items()
    }


def _shape_matches(actual: Sequence[int], declared: Sequence[int | None]) -> bool:
    return len(actual) == len(declared) and all(d is None or a == d for a, d in zip(actual, declared))


def _canonical_json(obj: Any) -> str:
    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"{type(o).__name__} is not JSON-serialisable")

    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False, default=default)


def prepare_arrays(
    arrays: Mapping[str, Any], fields: Mapping[str, dict], episodes: int
) -> tuple[dict[str, np.ndarray], list[str]]:
    """Check a producer's output against the schema and return (arrays in schema dtypes, garment_params JSON).

    Lossless dtype conversions are applied (bool -> uint8 masks, int64 -> int8 indices, float64 -> float32);
    anything else (missing/unknown field, wrong shape, values that do not survive the cast) raises
    ``ValueError`` naming the field.
    """
    arrays = dict(arrays)
    if "garment_params" not in arrays:
        raise ValueError("producer output: field 'garment_params' is missing")
    params = arrays.pop("garment_params")
    if len(params) != episodes:
        raise ValueError(f"producer output: garment_params has {len(params)} entries, expected {episodes}")
    params_json = []
    for p in params:
        if isinstance(p, (str, bytes)):
            p = json.loads(p)
        if not isinstance(p, dict):
            raise ValueError(f"producer output: garment_params entries must be dicts, got {type(p).__name__}")
        params_json.append(_canonical_json(p))
    unknown = sorted(set(arrays) - set(fields))
    if unknown:
        raise ValueError(f"producer output: unknown field {unknown[0]!r} (expected {', '.join(sorted(fields))})")
    out = {}
    for name, spec in fields.items():
        if name not in arrays:
            raise ValueError(f"producer output: field {name!r} is missing")
        src = np.asarray(arrays[name])
        dtype = np.dtype(spec["dtype"])
        if not _shape_matches(src.shape, [episodes, *spec["shape"]]):
            raise ValueError(f"producer output: field {name!r} has shape {src.shape}, expected "
                             f"{tuple([episodes, *spec['shape']])}")
        if src.dtype != dtype:
            same_float = src.dtype.kind == "f" and dtype.kind == "f"
            cast = src.astype(dtype)
            if not same_float and not np.array_equal(cast, src):
                raise ValueError(f"producer output: field {name!r} of dtype {src.dtype} does not convert "
                                 f"losslessly to {dtype}")
            src = cast
        out[name] = np.ascontiguousarray(src)
    return out, params_json


def value_problems(arrays: Mapping[str, np.ndarray], num_policies: int, num_garments: int) -> list[str]:
    """Range checks on one segment's arrays (actions in [-1, 1], binary masks, finite values, valid indices)."""
    problems = []

    def bad(name, what, mask):
        n = int(np.count_nonzero(mask))
        if n:
            eps = np.unique(np.nonzero(mask.reshape(mask.shape[0], -1).any(axis=1))[0])
            problems.append(f"{name}: {n} values {what} (episodes {', '.join(map(str, eps[:5]))}"
                            f"{', ...' if len(eps) > 5 else ''} of the segment)")

    for name in ("depth", "action", "reward", "nc", "coverage", "ni", "particles"):
        if name in arrays:
            bad(name, "not finite", ~np.isfinite(arrays[name]))
    if "action" in arrays:
        a = arrays["action"]
        bad("action", "outside [-1, 1]", np.isfinite(a) & (np.abs(a) > 1.0))
    if "reward" in arrays:
        r = arrays["reward"]
        # PlaNet-ClothPick's rules give -0.5 or +0.5 except r = NC_t - NC_{t-1} itself, which exceeds 0.5 when one
        # action raises NC by more than that (NC_t <= 0.98); so the reward lies in [-0.5, 1].
        bad("reward", "outside [-0.5, 1]", np.isfinite(r) & ((r < -0.5) | (r > 1.0)))
    for name in ("mask", "goal_mask"):
        if name in arrays:
            bad(name, "not in {0, 1}", arrays[name] > 1)
    if "policy" in arrays:
        p = arrays["policy"]
        bad("policy", f"not an index into the {num_policies} policies", (p < 0) | (p >= num_policies))
    if "garment" in arrays:
        g = arrays["garment"].reshape(-1, 1)
        bad("garment", f"not an index into the {num_garments} garments", (g < 0) | (g >= num_garments))
    return problems


# --- files, checksums, locks ----------------------------------------------------------------------------


def segment_name(index: int) -> str:
    return f"seg-{index:06d}.zarr"


def _files(folder: Path) -> list[str]:
    """Relative posix paths of the regular files under ``folder``, sorted, without the sidecar."""
    out = []
    for dirpath, _, names in os.walk(folder):
        for n in names:
            rel = Path(dirpath, n).relative_to(folder).as_posix()
            if rel != SIDECAR:
                out.append(rel)
    return sorted(out)


def hash_segment(folder: Path) -> tuple[str, int, dict[str, dict]]:
    """(checksum, bytes, per-file {bytes, sha256}) of a segment folder.

    The checksum is sha256 over the files in sorted path order, each contributing its path, a NUL, its size
    as 8 little-endian bytes and its content, so renaming or moving bytes between files changes it too.
    """
    total = hashlib.sha256()
    files = {}
    size = 0
    for rel in _files(folder):
        path = folder / rel
        n = path.stat().st_size
        h = hashlib.sha256()
        total.update(rel.encode() + b"\0" + n.to_bytes(8, "little"))
        with open(path, "rb") as f:
            while block := f.read(_BLOCK):
                h.update(block)
                total.update(block)
        files[rel] = {"bytes": n, "sha256": h.hexdigest()}
        size += n
    return total.hexdigest(), size, files


def _fsync_path(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(folder: Path) -> None:
    for dirpath, _, names in os.walk(folder):
        for n in names:
            _fsync_path(Path(dirpath, n))
        _fsync_path(Path(dirpath), directory=True)


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    with open(tmp, "w") as f:
        f.write(json.dumps(obj, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_path(path.parent, directory=True)


class FileLock:
    """An exclusive ``fcntl`` record lock on ``path`` (also honoured across NFS clients with lockd).

    With ``unlink=True`` the lock file is removed on release; acquiring re-checks that the locked inode is
    still the one at ``path``, so a waiter never holds a lock on a file that another process just unlinked.
    """

    def __init__(self, path: Path, *, blocking: bool = True, unlink: bool = False):
        self.path, self.blocking, self.unlink = Path(path), blocking, unlink
        self.fd: int | None = None

    def acquire(self) -> bool:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | (0 if self.blocking else fcntl.LOCK_NB))
            except OSError as e:
                os.close(fd)
                if e.errno in (errno.EAGAIN, errno.EACCES):
                    return False
                raise
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.fd = fd
                return True
            os.close(fd)  # the file was unlinked by its previous holder: lock the new one

    def release(self) -> None:
        if self.fd is None:
            return
        if self.unlink:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        os.close(self.fd)  # closing drops the lock
        self.fd = None

    def __enter__(self) -> FileLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    @property
    def held(self) -> bool:
        return self.fd is not None


def segment_lock(root: Path, index: int, *, blocking: bool) -> FileLock:
    """The lock a process holds while it writes (or removes leftovers of) segment ``index``."""
    return FileLock(Path(root) / SEGMENTS / f".lock-{index:06d}", blocking=blocking, unlink=True)


def _manifest_lock(root: Path) -> FileLock:
    return FileLock(Path(root) / MANIFEST_LOCK)


# --- manifest -------------------------------------------------------------------------------------------


def read_manifest(root: str | Path) -> dict:
    """Parse ``manifest.json``; ``FormatVersionError`` for an unknown version, ``DatasetError`` otherwise."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{root}: not a dataset (no {MANIFEST})")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: unreadable manifest ({e})") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path}: the manifest must be a JSON object")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise FormatVersionError(f"{path}: format_version {version!r} is not supported (this code reads "
                                 f"version {FORMAT_VERSION})")
    for key in ("config", "seed", "policies", "garments", "fields", "segments"):
        if key not in manifest:
            raise DatasetError(f"{path}: manifest has no {key!r}")
    return manifest


def _ordered_segments(segments: Mapping[str, dict]) -> dict[str, dict]:
    return {str(i): segments[str(i)] for i in sorted(int(k) for k in segments)}


def _config_differences(old: Mapping, new: Mapping, prefix: str = "") -> list[str]:
    diffs = []
    for key in sorted(set(old) | set(new), key=str):
        name = f"{prefix}{key}"
        if name == "episodes":
            continue
        a, b = old.get(key, "<unset>"), new.get(key, "<unset>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            diffs += _config_differences(a, b, f"{name}.")
        elif a != b:
            diffs.append(f"{name}: dataset has {a!r}, asked for {b!r}")
    return diffs


def _without_sim(config: Mapping) -> dict:
    return {k: v for k, v in config.items() if k != "sim"}


def _fields_compatible(old: Mapping[str, dict], new: Mapping[str, dict]) -> bool:
    """Same fields and dtypes; shapes equal where both are known (a null dim is a not-yet-known count)."""
    def dims_ok(a, b):
        return len(a) == len(b) and all(x is None or y is None or x == y for x, y in zip(a, b))

    return set(old) == set(new) and all(
        old[k]["dtype"] == new[k]["dtype"] and dims_ok(old[k]["shape"], new[k]["shape"]) for k in old)


def _merge_fields(manifest: dict, fields: Mapping[str, dict]) -> None:
    """Fill not-yet-known dims (the particle count) of the manifest's schema from a segment's actual one."""
    for name, spec in fields.items():
        if name in manifest["fields"] and None in manifest["fields"][name]["shape"]:
            manifest["fields"][name] = dict(spec)


def read_sidecar(folder: Path) -> dict | None:
    """The sidecar of a segment folder (checksum, sizes, schema, dataset header), None if absent or broken."""
    try:
        side = json.loads((folder / SIDECAR).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return side if isinstance(side, dict) and "checksum" in side and "episodes" in side else None


def _record(side: Mapping) -> dict:
    return {"episodes": side["episodes"], "checksum": side["checksum"], "bytes": side["bytes"]}


def committed_segments(root: str | Path) -> dict[int, dict]:
    """Sidecars of every committed segment folder (committed = renamed into place), by segment index."""
    seg_dir = Path(root) / SEGMENTS
    out = {}
    if seg_dir.is_dir():
        for entry in os.scandir(seg_dir):
            m = _SEG_RE.fullmatch(entry.name)
            if m and entry.is_dir():
                side = read_sidecar(Path(entry.path))
                if side is not None:
                    out[int(m.group(1))] = side
    return out


def committed_episodes(root: str | Path, index: int) -> int | None:
    """Episodes in committed segment ``index``, or None when it is not committed."""
    side = read_sidecar(Path(root) / SEGMENTS / segment_name(index))
    return None if side is None else int(side["episodes"])


def _new_manifest(info: Mapping[str, Any], versions: Mapping[str, str]) -> dict:
    """An empty manifest, keys in their fixed order (the manifest's bytes are part of determinism)."""
    manifest = {"format_version": FORMAT_VERSION, "config": dict(info["config"])}
    if "simulator" in info:  # (datasets begun before session 22 did not keep it)
        manifest["simulator"] = info["simulator"]
    return {**manifest, "seed": info["seed"], "versions": dict(versions), "policies": list(info["policies"]),
            "garments": list(info["garments"]), "fields": {k: dict(v) for k, v in info["fields"].items()},
            "segments": {}}


def prepare_dataset(root: str | Path, header: Mapping[str, Any]) -> tuple[dict, list[str]]:
    """Create the dataset at ``root`` or check that it matches ``header``; repair what a crash left behind.

    ``header`` holds ``config`` (a plain dict), ``seed``, ``policies``, ``garments``, ``fields`` and
    ``versions``. An existing dataset must have the same config except ``episodes``, which becomes the larger
    of the two. Under the manifest lock this also rebuilds a lost manifest from the segment sidecars,
    registers committed segments the manifest misses (a kill between rename and registration), forgets
    registered segments whose folder vanished, and removes temporary folders no live writer holds.
    Returns (manifest, notes) where notes describe the repairs.
    """
    root = Path(root)
    seg_dir = root / SEGMENTS
    seg_dir.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    with _manifest_lock(root):
        committed = committed_segments(root)
        if (root / MANIFEST).exists():
            manifest = read_manifest(root)
        elif committed:
            manifest = _new_manifest(committed[min(committed)]["dataset"], header["versions"])
            manifest["config"]["episodes"] = max(int(c["dataset"]["config"]["episodes"]) for c in committed.values())
            notes.append(f"rebuilt {MANIFEST} from {len(committed)} segment sidecars")
        else:
            manifest = _new_manifest(header, header["versions"])
        if "simulator" in manifest:
            # the resolved simulator decides, so overrides that pin a changed default's old value may resume
            diffs = _config_differences(manifest["simulator"], header["simulator"], "simulator.")
            diffs += _config_differences(_without_sim(manifest["config"]), _without_sim(header["config"]))
            if diffs and diffs[0].startswith("simulator."):
                diffs[0] += (" (if the installed simcloth changed this default, set the dataset's value under "
                             "`sim:` in the config to continue)")
        else:
            diffs = _config_differences(manifest["config"], header["config"])
            notes.append("the manifest predates resolved simulator configs: simcloth's defaults are not compared")
        for key in ("policies", "garments"):
            if list(manifest[key]) != list(header[key]):
                diffs.append(f"{key}: dataset has {manifest[key]}, asked for {list(header[key])}")
        if not diffs and not _fields_compatible(manifest["fields"], header["fields"]):
            diffs.append("fields: the stored field schema differs from the requested one")
        if diffs:
            raise DatasetError(f"{root}: existing dataset has a different config: " + "; ".join(diffs))
        before = json.dumps(manifest)
        manifest["config"] = {**manifest["config"],
                              "episodes": max(manifest["config"]["episodes"], header["config"]["episodes"])}
        segments = dict(manifest["segments"])

        for index, side in sorted(committed.items()):
            if segments.get(str(index)) == _record(side):
                continue
            checksum, _, _ = hash_segment(seg_dir / segment_name(index))
            if checksum == side["checksum"]:
                segments[str(index)] = _record(side)
                _merge_fields(manifest, side["fields"])
                notes.append(f"registered committed segment {index}")
            else:
                lock = segment_lock(root, index, blocking=False)
                if lock.acquire():
                    try:
                        shutil.rmtree(seg_dir / segment_name(index))
                        segments.pop(str(index), None)
                        notes.append(f"removed segment {index}: its files do not match its sidecar checksum")
                    finally:
                        lock.release()
        for key in list(segments):
            if int(key) not in committed:
                lock = segment_lock(root, int(key), blocking=False)
                if lock.acquire():
                    try:
                        if committed_episodes(root, int(key)) is None:
                            del segments[key]
                            notes.append(f"forgot segment {key}: its folder is missing; it will be regenerated")
                    finally:
                        lock.release()
        for entry in sorted(os.scandir(seg_dir), key=lambda e: e.name):
            m = _TEMP_RE.fullmatch(entry.name) or _LOCK_RE.fullmatch(entry.name)
            if not m:
                continue
            lock = segment_lock(root, int(m.group(1)), blocking=False)
            if lock.acquire():  # no live writer: whatever it left is garbage
                try:
                    if entry.name.startswith((".tmp-", ".old-")):
                        shutil.rmtree(entry.path, ignore_errors=True)
                        notes.append(f"removed leftover {entry.name}")
                finally:
                    lock.release()
        manifest["segments"] = _ordered_segments(segments)
        if json.dumps(manifest) != before or not (root / MANIFEST).exists():
            _write_json_atomic(root / MANIFEST, manifest)
    return manifest, notes


def commit_segment(root: str | Path, index: int, side: Mapping[str, Any]) -> None:
    """Register a renamed-into-place segment in the manifest (read-modify-write under the lock)."""
    root = Path(root)
    with _manifest_lock(root):
        manifest = read_manifest(root)
        before = json.dumps(manifest)
        _merge_fields(manifest, side["fields"])
        segments = dict(manifest["segments"])
        segments[str(index)] = _record(side)
        manifest["segments"] = _ordered_segments(segments)
        if json.dumps(manifest) != before:
            _write_json_atomic(root / MANIFEST, manifest)


# --- writer ---------------------------------------------------------------------------------------------


def _write_field(group: zarr.Group, name: str, data: np.ndarray, level: int) -> None:
    """One array per field, one episode per chunk, all of a segment's chunks in one shard file."""
    chunk = (1, *data.shape[1:])
    arr = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunk, shards=data.shape,
                             compressors=ZstdCodec(level=level, checksum=True), fill_value=0,
                             config={"write_empty_chunks": True})  # every field has its file
    arr[...] = data


def write_segment(
    root: str | Path,
    index: int,
    first_episode: int,
    arrays: Mapping[str, np.ndarray],
    garment_params: Sequence[str],
    *,
    dataset: Mapping[str, Any],
    compression_level: int = 3,
) -> dict:
    """Write one complete segment under a temporary name, fsync it and rename it into place.

    ``arrays`` come from :func:`prepare_arrays`. The caller must hold :func:`segment_lock` for ``index``.
    A committed segment with fewer episodes (the dataset grew past a short last segment) is replaced.
    ``dataset`` (config, seed, policies, garments, fields) is copied into the sidecar so a lost manifest can
    be rebuilt. Returns the sidecar dict; register it with :func:`commit_segment`.
    """
    root = Path(root)
    seg_dir = root / SEGMENTS
    episodes = len(next(iter(arrays.values())))
    tmp = seg_dir / f".tmp-{index:06d}-{uuid.uuid4().hex}"
    tmp.mkdir(parents=True)
    try:
        attrs = {"format_version": FORMAT_VERSION, "segment": index, "first_episode": first_episode,
                 "episodes": episodes, "garment_params": list(garment_params)}
        group = zarr.create_group(store=zarr.storage.LocalStore(tmp), attributes=attrs)
        for name in sorted(arrays):
            _write_field(group, name, arrays[name], compression_level)
        checksum, size, files = hash_segment(tmp)
        fields = {name: {"shape": list(a.shape[1:]), "dtype": str(a.dtype)} for name, a in sorted(arrays.items())}
        side = {"format_version": FORMAT_VERSION, "segment": index, "first_episode": first_episode,
                "episodes": episodes, "checksum": checksum, "bytes": size, "files": files, "fields": fields,
                "dataset": dict(dataset)}
        (tmp / SIDECAR).write_text(json.dumps(side, indent=1) + "\n")
        _fsync_tree(tmp)
        final = seg_dir / segment_name(index)
        if final.exists():
            old = seg_dir / f".old-{index:06d}-{uuid.uuid4().hex}"
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old)
        else:
            os.rename(tmp, final)
        _fsync_path(seg_dir, directory=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return side


def dataset_bytes(root: str | Path) -> int:
    """Size on disk of everything under ``root`` (apparent file sizes)."""
    total = 0
    for dirpath, _, names in os.walk(root):
        for n in names:
            with contextlib.suppress(FileNotFoundError):
                total += os.stat(os.path.join(dirpath, n)).st_size
    return total


# --- reader ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """What one episode is: its global episode number, segment, garment, parameters, seed and policies."""

    episode: int
    segment: int
    garment: str
    garment_params: dict
    seed: int
    policies: list[str]  # the policy that chose each action, len = T - 1


class Dataset:
    """A read-only snapshot of a dataset's committed segments (see ``open_dataset``)."""

    def __init__(self, root: Path, manifest: dict, verify_checksums: bool = False):
        self.path = root
        self.manifest = manifest
        self.verify_checksums = verify_checksums
        self.config: dict = manifest["config"]
        self.policies: list[str] = list(manifest["policies"])
        self.garments: list[str] = list(manifest["garments"])
        self.segments: tuple[int, ...] = tuple(sorted(int(k) for k in manifest["segments"]))
        counts = np.array([manifest["segments"][str(i)]["episodes"] for i in self.segments], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        per_seg = int(self.config["episodes_per_segment"])
        self.episode_ids = np.concatenate(
            [np.arange(i * per_seg, i * per_seg + c) for i, c in zip(self.segments, counts)] or [np.zeros(0)]
        ).astype(np.int64)
        self._groups: dict[int, zarr.Group] = {}
        self._attrs: dict[int, dict] = {}

    # -- shape of the data --

    @property
    def fields(self) -> dict[str, dict]:
        """Per-episode shape and dtype of each array field."""
        return self.manifest["fields"]

    @property
    def num_episodes(self) -> int:
        return int(self._starts[-1])

    @property
    def num_transitions(self) -> int:
        return self.num_episodes * (int(self.config["episode_steps"]))

    def __len__(self) -> int:
        return self.num_episodes

    def __repr__(self) -> str:
        return (f"Dataset({str(self.path)!r}, episodes={self.num_episodes}, segments={len(self.segments)}, "
                f"fields={sorted(self.fields)})")

    def refresh(self) -> Dataset:
        """A new snapshot that also sees segments committed since this one was opened."""
        return open_dataset(self.path, verify_checksums=self.verify_checksums)

    # -- locating episodes --

    def _locate(self, idx: int) -> tuple[int, int]:
        n = self.num_episodes
        i = int(idx)
        if i != idx or not -n <= i < n:
            raise IndexError(f"episode index {idx} out of range for {n} episodes")
        i %= n
        pos = int(np.searchsorted(self._starts, i, side="right")) - 1
        return pos, i - int(self._starts[pos])

    def _indices(self, episodes: Any) -> np.ndarray:
        if episodes is None:
            return np.arange(self.num_episodes)
        if isinstance(episodes, slice):
            return np.arange(self.num_episodes)[episodes]
        idx = np.asarray(episodes)
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
            raise TypeError("episodes must be None, a slice or a 1-D sequence of integers")
        n = self.num_episodes
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"episode indices out of range for {n} episodes")
        return idx.astype(np.int64) % max(n, 1)

    # -- segment access with integrity checks --

    def _segment_path(self, index: int) -> Path:
        return self.path / SEGMENTS / segment_name(index)

    def _group(self, index: int) -> zarr.Group:
        if index in self._groups:
            return self._groups[index]
        folder = self._segment_path(index)
        if not folder.is_dir():
            raise MissingSegmentError(f"segment {index}: {folder} is missing (listed in the manifest)")
        side = read_sidecar(folder)
        record = self.manifest["segments"][str(index)]
        if side is None or side["checksum"] != record["checksum"]:
            raise CorruptSegmentError(f"segment {index}: sidecar {SIDECAR} is missing or does not match the manifest "
                                      "(if a run extended this segment since the dataset was opened: refresh())")
        for rel, info in side["files"].items():
            try:
                size = (folder / rel).stat().st_size
            except FileNotFoundError:
                raise CorruptSegmentError(f"segment {index}: file {rel} is missing") from None
            if size != info["bytes"]:
                raise CorruptSegmentError(f"segment {index}: file {rel} has {size} bytes, expected {info['bytes']}")
        if self.verify_checksums and hash_segment(folder)[0] != record["checksum"]:
            raise CorruptSegmentError(f"segment {index}: checksum mismatch")
        try:
            group = zarr.open_group(store=zarr.storage.LocalStore(folder, read_only=True), mode="r")
            attrs = dict(group.attrs)
        except Exception as e:  # zarr raises assorted types for broken metadata
            raise CorruptSegmentError(f"segment {index}: cannot open ({type(e).__name__}: {e})") from None
        self._groups[index], self._attrs[index] = group, attrs
        return group

    def _read_segment(self, index: int, field: str, rows: int | np.ndarray | None) -> np.ndarray:
        """``rows``: None = the whole segment, an int = one episode (no episode axis), an array = those rows."""
        group = self._group(index)
        try:
            arr = group[field]
            if isinstance(arr, zarr.Group):
                raise TypeError("is a group, not an array")
            data = arr[...] if rows is None else arr[int(rows)] if np.ndim(rows) == 0 else arr.oindex[rows]
        except DatasetError:
            raise
        except Exception as e:  # zstd/crc/json errors surface as assorted exception types
            raise CorruptSegmentError(f"segment {index}: field {field!r} unreadable ({type(e).__name__}: {e})") from None
        data = np.asarray(data)
        spec = self.fields[field]
        shape = data.shape if np.ndim(rows) == 0 and rows is not None else data.shape[1:]
        if data.dtype != np.dtype(spec["dtype"]) or not _shape_matches(shape, spec["shape"]):
            raise CorruptSegmentError(f"segment {index}: field {field!r} has {data.dtype}{list(shape)}, "
                                      f"expected {spec['dtype']}{spec['shape']}")
        return data

    def _check_field(self, field: str) -> None:
        if field not in self.fields:
            hint = "; garment parameters come from episode_info()" if field == "garment_params" else ""
            raise KeyError(f"unknown field {field!r} (fields: {', '.join(sorted(self.fields))}){hint}")

    # -- public reading API --

    def read(self, field: str, idx: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """One field of one episode (int ``idx``) or of several (1-D ``idx``, stacked in that order), lazily.

        ``idx`` is the position in this snapshot (0 .. num_episodes - 1, committed segments in segment
        order). Array layout and the observation/action alignment: docs/dataset.md ("Alignment").
        """
        self._check_field(field)
        if np.ndim(idx) == 0:
            pos, off = self._locate(idx)
            return self._read_segment(self.segments[pos], field, off)
        return self.load([field], idx)[field]

    def load(self, fields: Sequence[str] | None = None, episodes: Any = None) -> dict[str, np.ndarray]:
        """Fields (default: all array fields) of the selected episodes (default: all) as in-memory arrays.

        Each result has a leading episode axis in the order of ``episodes``; see docs/dataset.md for layouts.
        """
        fields = sorted(self.fields) if fields is None else list(fields)
        for f in fields:
            self._check_field(f)
        idx = self._indices(episodes)
        pos = np.searchsorted(self._starts, idx, side="right") - 1
        out = {}
        for f in fields:
            spec = self.fields[f]
            shape = None
            result = None
            for p in np.unique(pos):
                sel = np.nonzero(pos == p)[0]
                rows = idx[sel] - self._starts[p]
                count = int(self._starts[p + 1] - self._starts[p])
                whole = len(rows) == count and np.array_equal(rows, np.arange(count))
                data = self._read_segment(self.segments[p], f, None if whole else rows)
                if result is None:
                    shape = data.shape[1:]
                    result = np.empty((len(idx), *shape), data.dtype)
                result[sel] = data
            if result is None:
                result = np.empty((0, *[0 if d is None else d for d in spec["shape"]]), np.dtype(spec["dtype"]))
            out[f] = result
        return out

    def episode_info(self, i: int) -> EpisodeInfo:
        """Garment name and parameters, seed and per-action policy names of episode ``i``."""
        pos, off = self._locate(i)
        index = self.segments[pos]
        self._group(index)
        params = self._attrs[index].get("garment_params")
        if not isinstance(params, list) or len(params) <= off:
            raise CorruptSegmentError(f"segment {index}: garment_params attribute is missing or too short")
        garment = int(self._read_segment(index, "garment", off))
        policy = self._read_segment(index, "policy", off)
        try:
            names = [self.policies[int(p)] for p in policy]
            garment_name = self.garments[garment]
        except IndexError:
            raise CorruptSegmentError(f"segment {index}: policy or garment index out of range") from None
        return EpisodeInfo(episode=int(self.episode_ids[int(self._starts[pos]) + off]), segment=index,
                           garment=garment_name, garment_params=json.loads(params[off]),
                           seed=int(self._read_segment(index, "seed", off)), policies=names)

    def split(self, name: str, fractions: Sequence[float] = (0.98, 0.01, 0.01),
              names: Sequence[str] = ("train", "val", "eval")) -> np.ndarray:
        """Sorted indices of the episodes in split ``name``.

        Each episode's split is a function of its seed only (a hash mapped onto the cumulative fractions),
        so adding segments never moves an episode between splits. Split sizes are therefore approximate.
        ``"all"``: every episode (a dataset generated only for evaluation).
        """
        if name == "all":
            return np.arange(self.num_episodes)
        if len(fractions) != len(names) or len(set(names)) != len(names):
            raise ValueError("split: fractions and names must have the same length and names must be distinct")
        if any(not (math.isfinite(f) and f >= 0) for f in fractions) or abs(sum(fractions) - 1.0) > 1e-6:
            raise ValueError(f"split: fractions must be >= 0 and sum to 1, got {list(fractions)}")
        if name not in names:
            raise ValueError(f"split: unknown split {name!r} (splits: {', '.join(names)}, all)")
        seeds = self.load(["seed"])["seed"]
        u = np.array([int.from_bytes(hashlib.sha256(b"clothwm-split:" + int(s).to_bytes(8, "little",
                      signed=True)).digest()[:8], "little") for s in seeds], np.float64) / 2.0**64
        edges = np.cumsum(fractions)
        which = np.minimum(np.searchsorted(edges, u, side="right"), len(names) - 1)
        return np.nonzero(which == list(names).index(name))[0]


def open_dataset(path: str | Path, *, verify_checksums: bool = False) -> Dataset:
    """Open the dataset at ``path``: a snapshot of the segments registered in its manifest.

    A generation running concurrently only ever adds complete, registered segments, so the snapshot never
    sees partial data. Every segment's file sizes are checked on first access; ``verify_checksums`` also
    re-hashes it. Errors: ``DatasetError`` (not a dataset), ``FormatVersionError``,
    ``MissingSegmentError`` / ``CorruptSegmentError`` (raised when the segment is first read).
    """
    root = Path(path)
    return Dataset(root, read_manifest(root), verify_checksums=verify_checksums)


def array_names(group: zarr.Group) -> set[str]:
    """Names of a segment group's arrays (zarr warns about the sidecar, which is ours and expected)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*not recognized as a component of a Zarr hierarchy")
        return set(group.array_keys())
