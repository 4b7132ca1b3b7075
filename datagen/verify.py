"""``datagen verify``: recompute checksums and check schema, shapes, dtypes, value ranges and counts.

Every bad segment is named with every problem found in it; problems that make a dataset unusable are
errors, states a running or unfinished generation leaves (fewer episodes than the target, committed
segments the manifest does not list yet, temporary folders) are warnings.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from datagen import store


@dataclasses.dataclass
class VerifyReport:
    path: Path
    errors: dict[str, list[str]] = dataclasses.field(default_factory=dict)  # "segment 3" / "manifest" -> problems
    warnings: list[str] = dataclasses.field(default_factory=list)
    episodes: int = 0
    segments: int = 0

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def bad_segments(self) -> list[int]:
        return sorted(int(k.split()[1]) for k in self.errors if k.startswith("segment "))

    def add(self, where: str, problem: str) -> None:
        self.errors.setdefault(where, []).append(problem)

    def lines(self) -> list[str]:
        out = [f"ERROR {where}: {p}" for where, ps in self.errors.items() for p in ps]
        out += [f"warning: {w}" for w in self.warnings]
        if self.ok:
            out.append(f"OK {self.path}: {self.segments} segments, {self.episodes} episodes verified")
        else:
            bad = self.bad_segments
            out.append(f"FAILED {self.path}: {len(bad)} bad segment(s)"
                       + (f": {', '.join(map(str, bad))}" if bad else "")
                       + (" and a bad manifest" if "manifest" in self.errors else ""))
        return out


def _check_files(folder: Path, record: dict, where: str, report: VerifyReport) -> bool:
    """Checksums and sizes against the manifest and the sidecar; False if the data cannot be trusted."""
    side = store.read_sidecar(folder)
    if side is None:
        report.add(where, f"sidecar {store.SIDECAR} is missing or unreadable")
        return False
    checksum, size, files = store.hash_segment(folder)
    good = True
    if side["episodes"] != record["episodes"]:
        report.add(where, f"sidecar says {side['episodes']} episodes, manifest {record['episodes']}")
        good = False
    if side["checksum"] != record["checksum"]:
        report.add(where, "sidecar checksum differs from the manifest's")
        good = False
    if checksum != record["checksum"]:
        expected = side.get("files", {})
        named = []
        for rel in sorted(set(expected) | set(files)):
            if rel not in files:
                named.append(f"{rel} missing")
            elif rel not in expected:
                named.append(f"{rel} unexpected")
            elif files[rel]["bytes"] != expected[rel]["bytes"]:
                named.append(f"{rel} has {files[rel]['bytes']} bytes, expected {expected[rel]['bytes']}")
            elif files[rel]["sha256"] != expected[rel]["sha256"]:
                named.append(f"{rel} content changed")
        report.add(where, "checksum mismatch" + (f" ({'; '.join(named)})" if named else ""))
        good = False
    if size != record["bytes"]:
        report.add(where, f"{size} bytes on disk, manifest says {record['bytes']}")
    return good


def verify_dataset(path: str | Path, *, check_values: bool = True) -> VerifyReport:
    """Check every registered segment of the dataset at ``path``; see the module docstring."""
    report = VerifyReport(Path(path))
    try:
        ds = store.open_dataset(path)
    except store.DatasetError as e:
        report.add("manifest", str(e))
        return report
    m = ds.manifest
    per_seg = int(ds.config["episodes_per_segment"])
    target = int(ds.config["episodes"])
    num_segments = -(-target // per_seg)
    seg_dir = ds.path / store.SEGMENTS
    for index in ds.segments:
        where = f"segment {index}"
        record = m["segments"][str(index)]
        folder = seg_dir / store.segment_name(index)
        if not folder.is_dir():
            report.add(where, f"folder {folder.name} is missing")
            continue
        expected = min(per_seg, target - index * per_seg)
        if index >= num_segments:
            report.add(where, f"index beyond the {num_segments} segments of {target} episodes")
        elif record["episodes"] > expected:
            report.add(where, f"holds {record['episodes']} episodes, at most {expected} expected")
        elif record["episodes"] < expected:
            report.warnings.append(f"{where} holds {record['episodes']} of {expected} episodes (a later run "
                                   "with more episodes extends it)")
        if not _check_files(folder, record, where, report):
            continue
        try:
            _check_contents(ds, index, record["episodes"], where, report, check_values)
        except store.DatasetError as e:
            report.add(where, str(e).removeprefix(f"{where}: "))
        report.segments += 1
        report.episodes += record["episodes"]
    registered = set(ds.segments)
    for index in sorted(set(store.committed_segments(ds.path)) - registered):
        report.warnings.append(f"segment {index} is committed but not in the manifest (the next "
                               "`datagen run` registers it)")
    leftovers = sorted(e.name for e in os.scandir(seg_dir) if e.name.startswith((".tmp-", ".old-"))) \
        if seg_dir.is_dir() else []
    if leftovers:
        report.warnings.append(f"{len(leftovers)} temporary folder(s) from an unfinished or running generation")
    committed = sum(r["episodes"] for r in m["segments"].values())
    if committed < target:
        report.warnings.append(f"{committed} of {target} episodes committed (incomplete: rerun `datagen run`)")
    return report


def _check_contents(ds: store.Dataset, index: int, episodes: int, where: str, report: VerifyReport,
                    check_values: bool) -> None:
    group = ds._group(index)
    attrs = ds._attrs[index]
    present = store.array_names(group)
    for name in sorted(set(ds.fields) - present):
        report.add(where, f"field {name!r} is missing")
    for name in sorted(present - set(ds.fields)):
        report.add(where, f"unexpected array {name!r}")
    for name in sorted(present & set(ds.fields)):
        arr, spec = group[name], ds.fields[name]
        want = [episodes, *spec["shape"]]
        if arr.dtype != np.dtype(spec["dtype"]) or not store._shape_matches(arr.shape, want):
            report.add(where, f"{name}: {arr.dtype}{list(arr.shape)}, expected {spec['dtype']}{want}")
        elif tuple(arr.chunks) != (1, *arr.shape[1:]):
            report.add(where, f"{name}: chunks {arr.chunks}, expected one episode per chunk")
    params = attrs.get("garment_params")
    if not isinstance(params, list) or len(params) != episodes:
        report.add(where, f"garment_params: expected {episodes} JSON strings")
    else:
        for k, p in enumerate(params):
            try:
                if not isinstance(json.loads(p), dict):
                    raise ValueError("not an object")
            except (TypeError, ValueError) as e:
                report.add(where, f"garment_params[{k}]: not a JSON object ({e})")
    if attrs.get("episodes") != episodes or attrs.get("segment") != index:
        report.add(where, "group attributes disagree with the manifest (segment index / episode count)")
    if check_values and present >= set(ds.fields):
        arrays = {name: ds._read_segment(index, name, None) for name in sorted(ds.fields)}
        for problem in store.value_problems(arrays, len(ds.policies), len(ds.garments)):
            report.add(where, problem)
