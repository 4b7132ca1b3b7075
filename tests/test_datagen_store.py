"""datagen storage: writer determinism, reader and alignment, verify, typed errors, config validation.

Everything runs against ``fake_producer``, a seeded NumPy stand-in for the simulator that encodes the time
step into the arrays so the alignment convention can be checked. The runner tests import it from here.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from clothwm.config import ConfigError, from_dict
from datagen import store
from datagen.config import POLICIES, DatagenConfig
from datagen.info import contact_sheet, format_summary, summarize
from datagen.runner import generate
from datagen.verify import verify_dataset

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


def fake_producer(cfg: DatagenConfig, index: int) -> dict:
    """Seeded stand-in for the simcloth producer: episode j depends only on (cfg.seed, j).

    Encodes time so alignment is testable: rgb[t, 0, 0, 0] = t, action[t, 0] = t / 100,
    reward[t] = (t + 1) / 100 (it is r_{t+1}), nc[t] = t / 100. Test hooks via environment: FAKE_LOG
    (append "pid segment" per call), FAKE_GPU_LOG (append "pid CUDA_VISIBLE_DEVICES XLA_PYTHON_CLIENT_PREALLOCATE"),
    FAKE_SLEEP (seconds per call).
    """
    if os.environ.get("FAKE_LOG"):
        with open(os.environ["FAKE_LOG"], "a") as f:
            f.write(f"{os.getpid()} {index}\n")
    if os.environ.get("FAKE_GPU_LOG"):
        with open(os.environ["FAKE_GPU_LOG"], "a") as f:
            env = [os.environ.get(k, "-") for k in ("CUDA_VISIBLE_DEVICES", "XLA_PYTHON_CLIENT_PREALLOCATE")]
            f.write(f"{os.getpid()} {' '.join(env)}\n")
    if os.environ.get("FAKE_SLEEP"):
        time.sleep(float(os.environ["FAKE_SLEEP"]))
    T, H = cfg.observations, cfg.image_size
    t = np.arange(T)
    eps = []
    for j, seed in zip(cfg.segment_range(index), cfg.episode_seeds(index)):
        rng = np.random.default_rng(seed)
        rgb = rng.integers(0, 256, (T, H, H, 3), dtype=np.uint8)
        rgb[:, 0, 0, 0] = t
        action = rng.uniform(-1, 1, (T - 1, 4)).astype(np.float32)
        action[:, 0] = t[:-1] / 100
        ep = {
            "rgb": rgb,
            "depth": rng.uniform(1.45, 1.5, (T, H, H)).astype(np.float32),
            "mask": rng.random((T, H, H)) < 0.3,  # bool on purpose: the writer casts it losslessly
            "goal_rgb": rng.integers(0, 256, (H, H, 3), dtype=np.uint8),
            "goal_mask": (rng.random((H, H)) < 0.4).astype(np.uint8),
            "action": action,
            "reward": ((t[1:]) / 100).astype(np.float32),
            "nc": (t / 100).astype(np.float32),
            "coverage": rng.uniform(0, 0.2, T).astype(np.float32),
            "ni": rng.uniform(0, 1, T).astype(np.float32),
            "success": t >= T - 2,
            "terminal": t == T - 1,
            "policy": rng.integers(0, len(POLICIES), T - 1),  # int64 -> int8 on write
            "garment": rng.integers(0, len(cfg.garments)),
            "seed": seed,
            "garment_params": {"side": float(rng.uniform(0.2, 0.7)), "episode": j},
        }
        if cfg.store_particles:
            ep["particles"] = rng.normal(size=(T, 9, 3)).astype(np.float32)
        eps.append(ep)
    out = {k: np.stack([e[k] for e in eps]) for k in eps[0] if k != "garment_params"}
    out["garment_params"] = [e["garment_params"] for e in eps]
    return out


def tiny(**kw) -> DatagenConfig:
    base = {"seed": 3, "episodes": 5, "episodes_per_segment": 2, "episode_steps": 4, "image_size": 16}
    return from_dict(DatagenConfig, base | kw)


def make(path: Path, cfg: DatagenConfig | None = None, **kw) -> store.Dataset:
    generate(cfg or tiny(), path, producer=fake_producer, progress=False, **kw)
    return store.open_dataset(path)


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): store.hash_segment(p)[0] for p in sorted((root / "segments").iterdir())}


def data_file(root: Path, segment: int, field: str) -> Path:
    """The one shard file holding ``field`` of ``segment``."""
    (path,) = [p for p in (root / "segments" / store.segment_name(segment) / field / "c").rglob("*") if p.is_file()]
    return path


def test_alignment_and_reader(tmp_path):
    ds = make(tmp_path / "d")
    assert (ds.num_episodes, ds.num_transitions, ds.segments) == (5, 20, (0, 1, 2))
    T = 5
    for i in range(ds.num_episodes):
        rgb, action, reward, nc = (ds.read(f, i) for f in ("rgb", "action", "reward", "nc"))
        assert rgb.shape == (T, 16, 16, 3) and action.shape == (T - 1, 4) and reward.shape == (T - 1,)
        np.testing.assert_array_equal(rgb[:, 0, 0, 0], np.arange(T))  # observation t at row t
        np.testing.assert_allclose(action[:, 0], np.arange(T - 1) / 100)  # action t taken at observation t
        np.testing.assert_allclose(reward, np.arange(1, T) / 100)  # reward[t] = r_{t+1}
        np.testing.assert_allclose(nc, np.arange(T) / 100)
    everything = ds.load()
    assert set(everything) == set(ds.fields) and everything["mask"].dtype == np.uint8
    picked = ds.load(["rgb", "seed"], [4, 0, 4])
    np.testing.assert_array_equal(picked["rgb"][0], ds.read("rgb", -1))
    np.testing.assert_array_equal(picked["seed"], everything["seed"][[4, 0, 4]])
    np.testing.assert_array_equal(ds.read("depth", [3, 1]), everything["depth"][[3, 1]])
    cfg = tiny()
    info = ds.episode_info(3)
    assert info.episode == 3 and info.segment == 1 and info.garment == "towel"
    assert info.seed == cfg.episode_seed(3) and info.garment_params["episode"] == 3
    assert info.policies == [POLICIES[p] for p in everything["policy"][3]]
    with pytest.raises(IndexError):
        ds.read("rgb", 5)
    with pytest.raises(KeyError, match="garment_params"):
        ds.read("garment_params", 0)


def test_same_seed_same_bytes_and_growth(tmp_path):
    make(tmp_path / "a")
    make(tmp_path / "b")
    assert (tmp_path / "a/manifest.json").read_bytes() == (tmp_path / "b/manifest.json").read_bytes()
    assert tree_hashes(tmp_path / "a") == tree_hashes(tmp_path / "b")
    make(tmp_path / "c", tiny(seed=4))
    assert set(tree_hashes(tmp_path / "a").values()).isdisjoint(tree_hashes(tmp_path / "c").values())
    # growing 5 -> 7 episodes rewrites the short last segment; the result equals a direct 7-episode run
    summary = generate(tiny(), tmp_path / "a", producer=fake_producer, progress=False, episodes=7)
    assert summary.written == (2, 3) and summary.skipped == (0, 1)
    make(tmp_path / "d", tiny(episodes=7))
    assert (tmp_path / "a/manifest.json").read_bytes() == (tmp_path / "d/manifest.json").read_bytes()
    assert tree_hashes(tmp_path / "a") == tree_hashes(tmp_path / "d")
    assert not [p for p in (tmp_path / "a/segments").iterdir() if p.name.startswith(".")]


def test_flipped_byte_and_truncated_file_named_by_verify(tmp_path):
    ds = make(tmp_path / "d")
    assert verify_dataset(ds.path).ok
    flipped = data_file(ds.path, 0, "rgb")
    data = bytearray(flipped.read_bytes())
    data[len(data) // 3] ^= 0x40
    flipped.write_bytes(bytes(data))
    truncated = data_file(ds.path, 2, "action")
    truncated.write_bytes(truncated.read_bytes()[:-7])
    report = verify_dataset(ds.path)
    assert not report.ok and report.bad_segments == [0, 2]
    text = "\n".join(report.lines())
    assert "rgb/c/0/0/0/0/0 content changed" in text and "action/c/0/0/0 has" in text
    reader = store.open_dataset(ds.path)
    with pytest.raises(store.CorruptSegmentError, match="segment 2"):
        reader.read("action", 4)  # size check on first access
    with pytest.raises(store.CorruptSegmentError, match="segment 0"):
        reader.read("rgb", 0)  # zstd frame checksum on decode
    with pytest.raises(store.CorruptSegmentError, match="segment 0"):
        store.open_dataset(ds.path, verify_checksums=True).read("nc", 0)
    np.testing.assert_allclose(reader.read("nc", 2), np.arange(5) / 100)  # an intact segment still reads


def test_missing_segment_and_rebuilt_manifest(tmp_path):
    ds = make(tmp_path / "d")
    manifest = (ds.path / "manifest.json").read_bytes()
    shutil.rmtree(ds.path / "segments/seg-000001.zarr")
    with pytest.raises(store.MissingSegmentError, match="segment 1"):
        store.open_dataset(ds.path).read("rgb", 2)
    assert verify_dataset(ds.path).bad_segments == [1]
    summary = generate(tiny(), ds.path, producer=fake_producer, progress=False)
    assert summary.written == (1,) and (ds.path / "manifest.json").read_bytes() == manifest
    # a lost manifest is rebuilt from the sidecars without regenerating anything
    (ds.path / "manifest.json").unlink()
    summary = generate(tiny(), ds.path, producer=fake_producer, progress=False)
    assert summary.written == () and any("rebuilt" in n for n in summary.notes)
    assert (ds.path / "manifest.json").read_bytes() == manifest


def test_resume_compares_the_resolved_simulator(tmp_path):
    """A simcloth default that changed since the dataset began stops the resume, naming it; pinning the dataset's
    value under ``sim`` continues. Manifests from before this check resume as before, with a note."""
    from simcloth.cloth import ClothConfig

    ds = make(tmp_path / "d", tiny(episodes=2))
    path = ds.path / "manifest.json"
    m = json.loads(path.read_text())
    skin = ClothConfig().self_collision_skin
    assert m["simulator"]["env"]["cloth"]["self_collision_skin"] == skin
    assert m["simulator"]["garment_defaults"]["towel"]["resolution"] > 0
    m["simulator"]["env"]["cloth"]["self_collision_skin"] = skin + 0.25  # as if made with an older default
    path.write_text(json.dumps(m))
    with pytest.raises(store.DatasetError, match=rf"simulator\.env\.cloth\.self_collision_skin: dataset has "
                                                 rf"{skin + 0.25}, asked for {skin} \(.*under `sim:`"):
        generate(tiny(episodes=4), ds.path, producer=fake_producer, progress=False)
    pinned = tiny(episodes=4, sim={"cloth": {"self_collision_skin": skin + 0.25}})
    assert generate(pinned, ds.path, producer=fake_producer, progress=False).written == (1,)
    del m["simulator"]
    path.write_text(json.dumps(m))
    summary = generate(tiny(episodes=5), ds.path, producer=fake_producer, progress=False)
    assert summary.written == (2,) and any("predates" in n for n in summary.notes)
    assert "simulator" not in json.loads(path.read_text())  # never claimed for segments made before


def test_format_version_and_config_mismatch_refused(tmp_path):
    ds = make(tmp_path / "d")
    with pytest.raises(store.DatasetError, match="image_size: dataset has 16, asked for 32"):
        generate(tiny(image_size=32), ds.path, producer=fake_producer, progress=False)
    with pytest.raises(store.DatasetError, match=r"policy\.noisy_oracle_std"):
        generate(tiny(policy={"noisy_oracle_std": 0.5}), ds.path, producer=fake_producer, progress=False)
    m = json.loads((ds.path / "manifest.json").read_text())
    m["format_version"] = 2
    (ds.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(store.FormatVersionError, match="format_version 2"):
        store.open_dataset(ds.path)
    with pytest.raises(store.FormatVersionError):
        generate(tiny(), ds.path, producer=fake_producer, progress=False)
    assert not verify_dataset(ds.path).ok
    with pytest.raises(store.DatasetError, match="not a dataset"):
        store.open_dataset(tmp_path / "nothing")


@pytest.mark.parametrize("bad, key", [
    ({"episodes": 0}, "episodes"),
    ({"bogus": 1}, "bogus"),
    ({"image_size": 4}, "image_size"),
    ({"flat_fraction": 1.5}, "flat_fraction"),
    ({"seed": -1}, "seed"),
    ({"compression_level": 0}, "compression_level"),
    ({"policy": {"mix": {"random": 0.5}}}, "policy.mix"),
    ({"policy": {"mix": {"randm": 1.0}}}, "policy.mix.randm"),
    ({"policy": {"mix": {"random": 1.5, "oracle": -0.5}}}, "policy.mix.oracle"),
    ({"policy": {"noisy_oracle_std": -1.0}}, "policy.noisy_oracle_std"),
    ({"garments": [{"kind": "towel", "weight": -1.0}]}, "garments[0].weight"),
    ({"garments": [{"kind": "towel", "weight": 0.5}, {"kind": "towel", "weight": 0.5}]}, "garments"),
    ({"garments": []}, "garments"),
    ({"episode_steps": "20"}, "episode_steps"),
])
def test_bad_config_names_key(bad, key):
    with pytest.raises(ConfigError) as e:
        from_dict(DatagenConfig, bad)
    assert str(e.value).startswith(f"{key}:"), str(e.value)


def test_segment_arithmetic_and_seeds():
    cfg = tiny(episodes=5, episodes_per_segment=2)
    assert cfg.num_segments == 3 and list(cfg.segment_range(2)) == [4]
    assert cfg.episode_seeds(1).tolist() == [cfg.episode_seed(2), cfg.episode_seed(3)]
    assert cfg.episode_seed(2) == tiny(episodes=100, episodes_per_segment=7).episode_seed(2)
    assert len({cfg.episode_seed(j) for j in range(50)}) == 50
    with pytest.raises(IndexError):
        cfg.segment_range(3)


def test_split_is_stable_under_growth(tmp_path):
    small = make(tmp_path / "d", tiny(episodes=40, episodes_per_segment=8, episode_steps=1, image_size=8))
    names, fr = ("train", "val", "eval"), (0.6, 0.2, 0.2)
    parts = [small.split(n, fr, names) for n in names]
    assert sorted(np.concatenate(parts).tolist()) == list(range(40)) and all(len(p) > 0 for p in parts)
    big = make(tmp_path / "d", tiny(episodes=40, episodes_per_segment=8, episode_steps=1, image_size=8), episodes=80)
    seeds_small, seeds_big = small.load(["seed"])["seed"], big.load(["seed"])["seed"]
    for n in names:
        assert set(seeds_small[small.split(n, fr, names)]) <= set(seeds_big[big.split(n, fr, names)])
    with pytest.raises(ValueError, match="sum to 1"):
        small.split("train", (0.5, 0.2, 0.2))
    assert small.split("all").tolist() == list(range(40))
    with pytest.raises(ValueError, match="unknown split 'al'"):
        small.split("al")


def test_producer_output_is_checked(tmp_path):
    def bad_action(cfg, index):
        out = fake_producer(cfg, index)
        out["action"][0, 1, 2] = 1.5
        return out

    def bad_dtype(cfg, index):
        out = fake_producer(cfg, index)
        out["rgb"] = out["rgb"].astype(np.float32) + 0.5
        return out

    def missing(cfg, index):
        out = fake_producer(cfg, index)
        del out["nc"]
        return out

    for producer, match in ((bad_action, r"segment 0: .*action: 1 values outside \[-1, 1\]"),
                            (bad_dtype, "segment 0: .*'rgb' of dtype float32"),
                            (missing, "segment 0: .*'nc' is missing")):
        with pytest.raises(ValueError, match=match):
            generate(tiny(), tmp_path / "d", producer=producer, progress=False)
        assert [p.name for p in (tmp_path / "d/segments").iterdir()] == []  # nothing half-written survives


def test_particles_and_info(tmp_path):
    ds = make(tmp_path / "d", tiny(store_particles=True, garments=[{"kind": "towel", "weight": 0.5},
                                                                    {"kind": "tshirt", "weight": 0.5}]))
    assert ds.fields["particles"] == {"shape": [5, 9, 3], "dtype": "float32"}
    assert ds.read("particles", 0).shape == (5, 9, 3) and ds.garments == ["towel", "tshirt"]
    s = summarize(ds)
    assert (s["episodes"], s["transitions"], s["segments"]) == (5, 20, 3)
    assert abs(sum(s["policy_mix"].values()) - 1.0) < 1e-9 and sum(s["garment_mix"].values()) == 5
    assert s["nc_initial"]["mean"] == pytest.approx(0.0) and s["nc_final"]["mean"] == pytest.approx(0.04)
    assert "NC final" in format_summary(s)
    import cv2

    png = contact_sheet(ds, tmp_path / "sheet.png", episodes=3, frames=4)
    img = cv2.imread(str(png))
    assert img.shape[0] > 3 * 32 and img.shape[1] >= 4 * 32
    assert (img[..., 2] > 200).sum() > 0  # red arrows drawn


def test_cli_run_verify_info(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(TESTS), os.environ.get("PYTHONPATH", "")]))

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "datagen.cli", *args], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=120)

    out = tmp_path / "d"
    r = cli("run", "--config", "configs/datagen/tiny.yaml", "--out", str(out), "--producer",
            "test_datagen_store:fake_producer", "--set", "episode_steps=2", "--set", "image_size=16")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("\n") == 1 and f"{out}: 4/4 episodes, 8 transitions" in r.stdout
    assert "transitions/s" in r.stdout and "MB on disk" in r.stdout
    r = cli("verify", str(out))
    assert r.returncode == 0 and r.stdout.startswith("OK")
    r = cli("info", str(out), "--sheet", str(tmp_path / "s.png"))
    assert r.returncode == 0 and "transitions 8" in r.stdout and (tmp_path / "s.png").is_file()
    r = cli("run", "--config", "configs/datagen/tiny.yaml", "--out", str(out), "--set", "policy.mix.random=0.9")
    assert r.returncode == 1 and r.stderr.strip().count("\n") == 0 and "policy.mix" in r.stderr
    for sub in ("run", "verify", "info"):
        assert cli(sub, "--help").returncode == 0
    data_file(out, 1, "nc").write_bytes(b"garbage")
    r = cli("verify", str(out))
    assert r.returncode == 1 and "ERROR segment 1" in r.stdout and "FAILED" in r.stdout
    r = cli("info", str(tmp_path / "missing"))
    assert r.returncode == 1 and "not a dataset" in r.stderr


@pytest.mark.parametrize("name", sorted(p.stem for p in (REPO / "configs/datagen").glob("*.yaml")))
def test_shipped_configs_load(name):
    from clothwm.config import load

    cfg = load(DatagenConfig, REPO / "configs/datagen" / f"{name}.yaml")
    assert cfg.image_size == 64 and cfg.episode_steps == 20
    if name == "tiny":
        assert cfg.episodes <= 8
