"""datagen runner: shards, worker processes, crash/resume (SIGKILL), concurrent runs, readers mid-run, Ray."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the fake producer lives beside this file

from test_datagen_store import REPO, TESTS, fake_producer, tiny, tree_hashes  # noqa: E402

from clothwm.config import ConfigError, to_dict  # noqa: E402
from datagen import store  # noqa: E402
from datagen.runner import generate, local_gpus, shard_segments  # noqa: E402
from datagen.verify import verify_dataset  # noqa: E402

ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(TESTS), os.environ.get("PYTHONPATH", "")]))

# Runs a generation in a subprocess and freezes it at a chosen point (marker file written), to be killed.
_HANGING = r"""
import json, pathlib, sys, time
from clothwm.config import from_dict
from datagen import runner, store
from datagen.config import DatagenConfig
from test_datagen_store import fake_producer

cfg = from_dict(DatagenConfig, json.loads(sys.argv[1]))
out, where, seg = pathlib.Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])
marker = out.parent / "hanging"

def freeze():
    marker.touch()
    time.sleep(600)

if where == "write":  # mid-segment: some of the segment's arrays are on disk under the temporary name
    write_field = store._write_field
    def hook(group, name, data, level):
        write_field(group, name, data, level)
        if group.attrs["segment"] == seg and name == "depth":
            freeze()
    store._write_field = hook
else:  # renamed into place but not yet registered in the manifest
    commit = store.commit_segment
    def hook(root, index, side):
        if index == seg:
            freeze()
        commit(root, index, side)
    store.commit_segment = hook
runner.generate(cfg, out, producer=fake_producer, progress=False)
"""


def _start_hanging(tmp_path: Path, cfg, where: str, seg: int, env=ENV) -> subprocess.Popen:
    out = tmp_path / "d"
    proc = subprocess.Popen([sys.executable, "-c", _HANGING, json.dumps(to_dict(cfg)), str(out), where, str(seg)],
                            cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / "hanging").exists():
        if proc.poll() is not None:
            raise AssertionError(f"generation exited early: {proc.stderr.read()}")
        assert time.monotonic() < deadline, "generation did not reach the freeze point"
        time.sleep(0.05)
    return proc


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stderr.close()


def _leftovers(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "segments").iterdir() if p.name.startswith("."))


def test_shard_selection_and_arguments():
    assert shard_segments(7, 0, 3) == [0, 3, 6] and shard_segments(7, 2, 3) == [2, 5]
    assert sorted(shard_segments(7, 0, 2) + shard_segments(7, 1, 2)) == list(range(7))
    with pytest.raises(ConfigError, match="^shard_index"):
        shard_segments(7, 3, 3)
    with pytest.raises(ConfigError, match="^num_shards"):
        shard_segments(7, 0, 0)
    with pytest.raises(ConfigError, match="^backend"):
        generate(tiny(), "/nonexistent/x", producer=fake_producer, backend="slurm")
    with pytest.raises(ConfigError, match="^producer"):
        generate(tiny(), "/nonexistent/x", producer="no_such_module:f")


def test_shards_and_workers_match_one_run(tmp_path):
    generate(tiny(), tmp_path / "one", producer=fake_producer, progress=False)
    s0 = generate(tiny(), tmp_path / "sharded", producer=fake_producer, progress=False, shard_index=0, num_shards=2)
    assert s0.written == (0, 2) and not s0.complete and s0.episodes == 3
    assert store.open_dataset(tmp_path / "sharded").segments == (0, 2)
    s1 = generate(tiny(), tmp_path / "sharded", producer=fake_producer, progress=False, shard_index=1, num_shards=2)
    assert s1.written == (1,) and s1.complete and s1.episodes == 5
    spawned = generate(tiny(), tmp_path / "spawned", producer=fake_producer, progress=False, workers=2)
    assert spawned.written == (0, 1, 2)
    reference = (tmp_path / "one/manifest.json").read_bytes()
    for other in ("sharded", "spawned"):
        assert (tmp_path / other / "manifest.json").read_bytes() == reference
        assert tree_hashes(tmp_path / other) == tree_hashes(tmp_path / "one")
    again = generate(tiny(), tmp_path / "one", producer=fake_producer, progress=False)
    assert again.written == () and again.skipped == (0, 1, 2)


@pytest.mark.parametrize("gpus, workers", [(["0", "1"], 2), (["3"], 2)])
def test_local_workers_are_spread_over_the_gpus(tmp_path, monkeypatch, gpus, workers):
    log = tmp_path / "gpus.log"
    monkeypatch.setenv("FAKE_GPU_LOG", str(log))
    monkeypatch.setenv("FAKE_SLEEP", "0.5")  # so both workers take a segment
    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    s = generate(tiny(), tmp_path / "d", producer=fake_producer, progress=False, workers=workers, gpus=gpus)
    assert s.written == (0, 1, 2) and any("over GPUs" in n for n in s.notes)
    seen = {pid: (gpu, prealloc) for pid, gpu, prealloc in (line.split() for line in log.read_text().splitlines())}
    assert len(seen) == workers
    if len(gpus) == workers:  # one worker per GPU, each keeps XLA's preallocation
        assert sorted(g for g, _ in seen.values()) == gpus and {p for _, p in seen.values()} == {"-"}
    else:  # two workers share the GPU: no preallocation
        assert set(seen.values()) == {(gpus[0], "false")}
    assert tree_hashes(tmp_path / "d") == tree_hashes(generate(tiny(), tmp_path / "one", producer=fake_producer,
                                                               progress=False).path)


def test_gpu_detection_reads_cuda_visible_devices(monkeypatch, tmp_path, capsys):
    from datagen import cli

    out = tmp_path / "never"
    assert cli.main(["run", "--config", str(REPO / "configs/datagen/tiny.yaml"), "--out", str(out),
                     "--gpus", "0,,1"]) == 1
    assert "--gpus" in capsys.readouterr().err and not out.exists()
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2,0")
    assert local_gpus() == ["2", "0"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "1,-1,3")  # CUDA ignores everything from an invalid entry on
    assert local_gpus() == ["1"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert local_gpus() == []


def test_reader_during_generation_sees_only_committed(tmp_path):
    cfg = tiny(episodes=8)
    proc = _start_hanging(tmp_path, cfg, "write", 2)
    try:
        root = tmp_path / "d"
        assert any(p.startswith(".tmp-000002-") for p in _leftovers(root))  # segment 2 is half-written
        ds = store.open_dataset(root)
        assert ds.segments == (0, 1) and ds.num_episodes == 4
        assert ds.load(["rgb", "action"])["rgb"].shape[0] == 4
        report = verify_dataset(root)
        assert report.ok and any("temporary" in w for w in report.warnings)
    finally:
        _kill(proc)


def test_sigkill_mid_segment_then_rerun_matches_uninterrupted(tmp_path):
    cfg = tiny(episodes=8)
    _kill(_start_hanging(tmp_path, cfg, "write", 2))
    root = tmp_path / "d"
    assert any(p.startswith(".tmp-000002-") for p in _leftovers(root))
    summary = generate(cfg, root, producer=fake_producer, progress=False)
    assert summary.written == (2, 3) and summary.skipped == (0, 1)
    assert any("removed leftover .tmp-000002-" in n for n in summary.notes)
    generate(cfg, tmp_path / "ref", producer=fake_producer, progress=False)
    assert (root / "manifest.json").read_bytes() == (tmp_path / "ref/manifest.json").read_bytes()
    assert tree_hashes(root) == tree_hashes(tmp_path / "ref")
    assert _leftovers(root) == []


def test_kill_after_rename_registers_instead_of_regenerating(tmp_path, monkeypatch):
    cfg = tiny(episodes=8)
    log = tmp_path / "calls.log"
    _kill(_start_hanging(tmp_path, cfg, "commit", 1, env=dict(ENV, FAKE_LOG=str(log))))
    root = tmp_path / "d"
    assert store.committed_episodes(root, 1) == 2 and "1" not in store.read_manifest(root)["segments"]
    before = len(log.read_text().splitlines())
    monkeypatch.setenv("FAKE_LOG", str(log))
    summary = generate(cfg, root, producer=fake_producer, progress=False)
    monkeypatch.delenv("FAKE_LOG")
    calls = [int(line.split()[1]) for line in log.read_text().splitlines()]
    assert calls[before:] == [2, 3] and calls.count(1) == 1  # segment 1 produced once, then registered
    assert summary.written == (2, 3)
    assert any("registered committed segment 1" in n for n in summary.notes)
    generate(cfg, tmp_path / "ref", producer=fake_producer, progress=False)
    assert (root / "manifest.json").read_bytes() == (tmp_path / "ref/manifest.json").read_bytes()
    assert _leftovers(root) == []


def test_two_concurrent_runs_never_write_the_same_segment(tmp_path):
    out, log = tmp_path / "d", tmp_path / "calls.log"
    env = dict(ENV, FAKE_LOG=str(log), FAKE_SLEEP="0.3")
    cmd = [sys.executable, "-m", "datagen.cli", "run", "--config", "configs/datagen/tiny.yaml", "--out", str(out),
           "--producer", "test_datagen_store:fake_producer", "--workers", "2", "--no-progress",
           "--set", "episodes=12", "--set", "episode_steps=2", "--set", "image_size=16"]
    procs = [subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [p.communicate(timeout=180) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    calls = [line.split() for line in log.read_text().splitlines()]
    segments = sorted(int(s) for _, s in calls)
    assert segments == list(range(6))  # every segment produced exactly once across both runs
    assert len({pid for pid, _ in calls}) >= 2  # by more than one worker process
    manifest = store.read_manifest(out)
    assert sorted(map(int, manifest["segments"])) == list(range(6))
    assert sum(r["episodes"] for r in manifest["segments"].values()) == 12
    assert all("12/12 episodes" in r[0] for r in results)
    wrote = [int(re.search(r"this run wrote (\d+) segments", r[0]).group(1)) for r in results]
    assert sum(wrote) == 6
    assert verify_dataset(out).ok and _leftovers(out) == []


def test_ray_backend_matches_local(tmp_path, monkeypatch):
    """On a local Ray instance that says it has two GPUs every segment's task is given one of them (a task that
    asks for none would see both, like every other task), and the dataset is byte-identical to a local run's."""
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'clothwm[ray]')")
    monkeypatch.setenv("PYTHONPATH", ENV["PYTHONPATH"])  # Ray workers inherit it and import the fake producer
    log = tmp_path / "gpus.log"
    monkeypatch.setenv("FAKE_GPU_LOG", str(log))
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        summary = generate(tiny(), tmp_path / "ray", producer=fake_producer, backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert summary.written == (0, 1, 2) and summary.complete
    seen = [line.split()[1] for line in log.read_text().splitlines()]
    assert len(seen) == 3 and set(seen) <= {"0", "1"}, seen
    monkeypatch.delenv("FAKE_GPU_LOG")
    generate(tiny(), tmp_path / "local", producer=fake_producer, progress=False)
    assert (tmp_path / "ray/manifest.json").read_bytes() == (tmp_path / "local/manifest.json").read_bytes()
    assert tree_hashes(tmp_path / "ray") == tree_hashes(tmp_path / "local")
